"""``gcs tune``: identify the vehicle as the ground station sees it, then design every law's gains.

* :mod:`gcs.tools.tune.manoeuvre` — the identification manoeuvre: velocity doublets per channel, added
  to the commands of a holding law (pure).
* :mod:`gcs.tools.tune.ident` — a model per channel fitted to the commands sent and the motion measured:
  gain, lag(s) and dead time, with the fit's quality (pure).
* :mod:`gcs.tools.tune.design` — HODFC, PID and ADRC gains from the model, to one bandwidth per channel
  chosen from the delay and the noise (pure).
* :mod:`gcs.tools.tune.session` — flying the manoeuvre (``gcs fly``'s flight, failsafes and recording),
  fitting, designing and writing the gain file with its plots.
"""
