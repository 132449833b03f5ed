"""The loops that fly: :class:`~gcs.runtime.flight.Flight` (one vehicle's tick pipeline and its
loop), :class:`~gcs.runtime.fleet_loop.FleetLoop` (every vehicle of a fleet from one thread) and
:class:`~gcs.runtime.fleet.FleetFlight` (a fleet's flights, plant and recording).

Imports :mod:`gcs.core`, :mod:`gcs.io`, :mod:`gcs.record` and :mod:`gcs.wire`.
"""
