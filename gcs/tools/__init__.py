"""The offline tools on recordings: the report and the run list (:mod:`~gcs.tools.report`), the
replay in the Rerun viewer (:mod:`~gcs.tools.replay`) and the tuning pipeline
(:mod:`gcs.tools.tune`: manoeuvre, model fit, gain design).

Imports :mod:`gcs.record`, :mod:`gcs.core` and :mod:`gcs.wire`; the command lines are in
:mod:`gcs.cli`.
"""
