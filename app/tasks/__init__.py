"""Job handlers, one module per job kind: the glue between app/ and ml/ (DESIGN.md).

A handler downloads its inputs, calls one `ml` step, uploads the outputs and writes rows.
Importing this package registers every handler; only workers import it (routes enqueue
through `app.jobkinds`).
"""

from app.tasks import annotate, evaluate, map_build, train

__all__ = ["annotate", "evaluate", "map_build", "train"]
