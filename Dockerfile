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
COPY scenarios ./scenarios
COPY scenes ./scenes

# Daemons log to stdout; SIGTERM is their clean-shutdown signal (the controller parks).
ENV PYTHONUNBUFFERED=1
STOPSIGNAL SIGTERM
ENTRYPOINT ["workcell"]
CMD ["--help"]
