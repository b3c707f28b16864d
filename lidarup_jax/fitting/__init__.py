"""The library training loop (`fit`), its device meshes (`parallel`) and its metrics log (`metrics_log`)."""
