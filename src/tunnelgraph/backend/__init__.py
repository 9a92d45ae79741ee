"""The back-ends: `none` and `sequential` (the source method, `sequential.py`) and the joint
factor graph (`graph/`); `solve.py` dispatches by method name. Back-ends read records
(`tunnelgraph.records`), never the front-end."""
