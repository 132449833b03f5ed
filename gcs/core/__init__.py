"""The pure flight core: configuration, trajectories, the flight sequencer, mocap fusion,
disturbance models, the control core (laws, limits, geofence) and the flight metrics.

No I/O beyond reading configuration files, no clock reads (time is passed in), no sockets. Imports
only :mod:`gcs.wire` and ``controllers``.
"""
