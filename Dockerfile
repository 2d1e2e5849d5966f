# One image for the cell's daemons (sim, vision, planner, controller, bridge): `workcell COMMAND`.
# Built by compose.yaml; the router is the official eclipse/zenoh image.
FROM python:3.11-slim

# OpenCV headless needs libGL-free runtime libraries only; pyserial needs nothing else.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /workcell
COPY pyproject.toml README.md ./
COPY cell ./cell
COPY protocol ./protocol
COPY services ./services
COPY sim ./sim
RUN pip install --no-cache-dir .
# Compile the C-space kernel (numba) once into the image's cache, not at each daemon's start.
ENV NUMBA_CACHE_DIR=/workcell/.numba-cache
RUN python -c "from cell.cspace import blocked_units; from cell.obstacles import Cylinder; \
    blocked_units([Cylinder((0.0, 310.0), 60.0, 140.0)])"
COPY scenarios ./scenarios
COPY scenes ./scenes

# Daemons log to stdout; SIGTERM is their clean-shutdown signal (the controller parks).
ENV PYTHONUNBUFFERED=1
STOPSIGNAL SIGTERM
ENTRYPOINT ["workcell"]
CMD ["--help"]
