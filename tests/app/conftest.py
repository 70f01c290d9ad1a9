"""The serving tests' fixtures (tests/app/serving_world.py), defined once for tests/app.

A session-scoped fixture imported into several test modules is a fixture of each module, built
once per module; defined here it is built once per run, for every module that asks for it.
"""

from tests.app.serving_world import reg, served

__all__ = ["reg", "served"]
