# The cell in containers: a Zenoh router (the official image, config in deploy/) and the four
# daemons from one image built by ./Dockerfile, each in client mode against the router.
#
# The router authenticates every party (user/password) and enforces the cell's access table
# (protocol/acl.py: a party may say only what the catalogue lets it).  Its config and the
# secrets come from `workcell acl`; make them once (the secrets stay out of git):
#
#   workcell acl --cell rm501 --listen tcp/0.0.0.0:7447 --out deploy
#   docker compose up --build                                   # the §6.6 demonstration
#   WORKCELL_SCENARIO=two_obstacles.toml docker compose up      # another file in ./scenarios
#   WORKCELL_SCENARIOS=/my/dir docker compose up                 # your scenarios
#   WORKCELL_ROUTER_PORT=7448 docker compose up                  # router on host 127.0.0.1:7448
#
# Another cell: `workcell acl --cell b ... --out deploy`, then `WORKCELL_CELL=b docker compose up`.
# The router is published on the host's loopback only; watch it from the host with
# `workcell watch --connect tcp/127.0.0.1:7447 --mode client` (the observer's credentials).
#
# The commands below are built by services/cellup/commands.py (the same builder `workcell up`
# uses); tests/cellup/test_compose.py fails if they drift apart.  Keep each command on one line.

x-daemon: &daemon
  image: workcell:latest
  build: .
  depends_on:
    - router
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 15s
  volumes:
    - ${WORKCELL_SCENARIOS:-./scenarios}:/workcell/scenarios:ro

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenohd/zenohd.json5"]
    restart: unless-stopped
    volumes:
      - ./deploy/zenohd.json5:/etc/zenohd/zenohd.json5:ro
    secrets:
      - workcell-users
    ports:
      # host loopback only: the router's access control is what guards the cell
      - "127.0.0.1:${WORKCELL_ROUTER_PORT:-7447}:7447/tcp"

  sim:
    <<: *daemon
    command: ["sim", "--scenario", "/workcell/scenarios/${WORKCELL_SCENARIO:-demo_beer_can.toml}", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}", "--credentials", "/run/secrets/workcell-sim"]
    secrets:
      - workcell-sim

  vision:
    <<: *daemon
    command: ["vision", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}", "--credentials", "/run/secrets/workcell-vision"]
    secrets:
      - workcell-vision

  planner:
    <<: *daemon
    command: ["planner", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}", "--credentials", "/run/secrets/workcell-planner"]
    secrets:
      - workcell-planner

  controller:
    <<: *daemon
    # The controller parks the arm and zeroes its DACs on SIGTERM; stop it before the sim.
    depends_on:
      - router
      - sim
    command: ["controller", "--g64", "zenoh:?mode=client&connect=tcp/router:7447", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}", "--credentials", "/run/secrets/workcell-controller"]
    secrets:
      - workcell-controller
    # A real G64 bridge on a serial cable instead of the sim: pass the device through and
    # replace the --g64 URL, e.g.
    #   devices: ["/dev/ttyUSB0:/dev/ttyUSB0"]
    #   --g64 serial:///dev/ttyUSB0?baud=115200

  operator:
    <<: *daemon
    # Plays the scenario's [[task]]s once the controller has calibrated (the code of
    # `workcell up`'s operator), then exits: 0, or 1 if the planner refused a task.
    restart: "no"
    depends_on:
      - router
      - planner
      - controller
    command: ["operator", "--scenario", "/workcell/scenarios/${WORKCELL_SCENARIO:-demo_beer_can.toml}", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}", "--credentials", "/run/secrets/workcell-operator"]
    secrets:
      - workcell-operator

# `workcell acl --out deploy` writes these (mode 0600; deploy/credentials/ is git-ignored).
# Each daemon gets only its own user's line; the router gets them all.
secrets:
  workcell-users:
    file: ./deploy/credentials/users
  workcell-sim:
    file: ./deploy/credentials/sim@${WORKCELL_CELL:-rm501}
  workcell-vision:
    file: ./deploy/credentials/vision@${WORKCELL_CELL:-rm501}
  workcell-planner:
    file: ./deploy/credentials/planner@${WORKCELL_CELL:-rm501}
  workcell-controller:
    file: ./deploy/credentials/controller@${WORKCELL_CELL:-rm501}
  workcell-operator:
    file: ./deploy/credentials/operator@${WORKCELL_CELL:-rm501}
