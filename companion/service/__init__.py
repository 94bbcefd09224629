"""The on-board service (shell around the VO core): MAVLink link, clock mapping, frame sources,
altitude, flight log, telemetry, orchestration. See docs/service.md."""
from .service import Service, ServiceError  # noqa: F401
