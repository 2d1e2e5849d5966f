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
# Install, then drop the source copies: the daemons import the installed package, and numba's
# cache is keyed by the compiled file's path, so the kernel must be compiled from there too.
RUN pip install --no-cache-dir . && rm -rf cell protocol services sim
# Compile the C-space kernel (numba) once into the image's cache, not at each daemon's start
# (run from / so that the installed package, not a source tree, is what gets imported).
ENV NUMBA_CACHE_DIR=/workcell/.numba-cache
RUN cd / && python -c "from cell.cspace import warm_up; print(f'kernel compiled in {warm_up():.0f} s')"
COPY scenarios ./scenarios
COPY scenes ./scenes

# Daemons log to stdout; SIGTERM is their clean-shutdown signal (the controller parks).
ENV PYTHONUNBUFFERED=1
STOPSIGNAL SIGTERM
ENTRYPOINT ["workcell"]
CMD ["--help"]
