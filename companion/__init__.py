"""companion: GPS-denied visual odometry for small UAVs from one downward camera.

Pure core (no I/O, no clocks, no asyncio): :mod:`companion.geometry`, :mod:`companion.attitude`,
:mod:`companion.surf`, :mod:`companion.odometry`, :mod:`companion.config`, :mod:`companion.types`.
Thin shell around it: :mod:`companion.service` (MAVLink link, frame sources, telemetry, flight
log), :mod:`companion.flight` (flight folders), :mod:`companion.cli`.
"""
__version__ = "0.1.0"
