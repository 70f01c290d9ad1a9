"""Road map: graph, segments, routing and collection planning (see ml/roadmap/planning.py)."""
