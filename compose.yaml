# The cell in containers: a Zenoh router (the official image, config in deploy/) and the four
# daemons from one image built by ./Dockerfile, each in client mode against the router.
#
#   docker compose up --build                                   # the §6.6 demonstration
#   WORKCELL_SCENARIO=two_obstacles.toml docker compose up      # another file in ./scenarios
#   WORKCELL_SCENARIOS=/my/dir WORKCELL_CELL=b docker compose up # your scenarios, cell "b"
#   WORKCELL_ROUTER_PORT=7448 docker compose up                  # router published on host 7448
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
      - ./deploy:/etc/zenohd:ro
    ports:
      - "${WORKCELL_ROUTER_PORT:-7447}:7447/tcp"

  sim:
    <<: *daemon
    command: ["sim", "--scenario", "/workcell/scenarios/${WORKCELL_SCENARIO:-demo_beer_can.toml}", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}"]

  vision:
    <<: *daemon
    command: ["vision", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}"]

  planner:
    <<: *daemon
    command: ["planner", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}"]

  controller:
    <<: *daemon
    # The controller parks the arm and zeroes its DACs on SIGTERM; stop it before the sim.
    depends_on:
      - router
      - sim
    command: ["controller", "--g64", "zenoh:?mode=client&connect=tcp/router:7447", "--mode", "client", "--connect", "tcp/router:7447", "--cell", "${WORKCELL_CELL:-rm501}"]
    # A real G64 bridge on a serial cable instead of the sim: pass the device through and
    # replace the --g64 URL, e.g.
    #   devices: ["/dev/ttyUSB0:/dev/ttyUSB0"]
    #   --g64 serial:///dev/ttyUSB0?baud=115200
