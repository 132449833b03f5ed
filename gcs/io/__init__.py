"""The station's adapters to the outside: the MAVLink link, mocap and clock over Zenoh, the
disturbance endpoints, vehicle ownership tokens and the SITL plant as a child process.

Each adapter turns what arrives on the wire into the core's types (a MAVLink HEARTBEAT into a
:class:`gcs.core.sequencer.VehicleHeartbeat`) and back. Imports :mod:`gcs.wire`, :mod:`gcs.core`,
``controllers`` and (for the SITL child's configuration) ``plant_sim``; never the recorder or the
loops.
"""
