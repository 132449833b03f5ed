"""What the station and the SITL plant share, importable by both.

The wire and its edge: frame conversions (:mod:`~gcs.wire.frames`), the PoseStamped codec
(:mod:`~gcs.wire.cdr`), the Zenoh keys and payloads (:mod:`~gcs.wire.simproto`), Zenoh session
configuration (:mod:`~gcs.wire.zenoh_conf`), the MAVLink 2 signing-timestamp guard
(:mod:`~gcs.wire.signing`), free loopback ports (:mod:`~gcs.wire.ports`), and the error base and
exit codes both console programs use (:mod:`~gcs.wire.errors`).

A leaf package: its modules import the standard library, third-party packages and ``controllers``
(itself a leaf; :func:`controllers.angles.wrap_pi` is the project's one angle wrap), nothing else of
this project, so that ``plant_sim`` can use them without depending on the station.
"""
