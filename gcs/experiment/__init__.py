"""Experiments: scenario suites flown for several controllers and seeds with the paper-style report
(:mod:`~gcs.experiment.suites`), the in-process runner that flies the control core against the SITL
plant without transports (:mod:`~gcs.experiment.inprocess`), and the paper platform's calibration
(:mod:`~gcs.experiment.calibrate_paper`).

May import every package but :mod:`gcs.cli`; ``plant_sim`` never imports it.
"""
