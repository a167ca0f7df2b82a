"""The single-plant services: plant, proxy, twin, evaluator and replay (``python -m
twinsync.services.single.<name>``)."""
