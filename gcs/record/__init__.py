"""Recording and telemetry: a flight's files (samples.parquet, events.jsonl, metrics.json), what a
folder is and its status, the shared writer threads, the Rerun log and the dashboard's blueprint.

Imports :mod:`gcs.core` (the configuration it writes, the metrics it computes) and :mod:`gcs.wire`.
"""
