# The OPEN dev profile, for a laptop only: no authentication, no access control. Anyone who
# reaches the router can publish anything, alarms and controls included (a forged alarm halts
# the victim; forged scores take it over). The router is still published on loopback only.
#   docker compose -f docker-compose.yml -f docker-compose.dev.yml up
# No credentials are needed; no secrets are mounted.
services:
  router:
    command: ["-c", "/cfg/config/router-dev.json5", "--listen", "tcp/0.0.0.0:7447"]
    volumes: !reset ["./config:/cfg/config:ro"]

  # A pool of one (member monitor-1): `--profile mesh` adds a second router and a second
  # member, which then share the runs and take each other's over (docs/scale-out.md). Dev
  # profile only: the secure profile's access control does not grant the pool's keys yet.
  monitor:
    volumes: !reset []
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router:7447", "--metrics-port", "9464",
              "--metrics-address", "0.0.0.0", "--share-runs", "--member-id", "monitor-1"]
    healthcheck:
      test: ["CMD", "rlguard", "alive", "--run-id", "*", "--nodes", "monitor",
             "--connect", "tcp/router:7447"]

  proxy:
    volumes: !reset []
    command: ["node", "proxy", "--run-id", "run-0", "--domain", "cartpole", "--attack", "uniform",
              "--attack-from-episode", "5", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "proxy",
             "--connect", "tcp/router:7447"]

  victim:
    volumes: !reset []
    command: ["node", "victim", "--run-id", "run-0", "--domain", "cartpole",
              "--on-monitor-loss", "halt", "--connect", "tcp/router:7447", "--metrics-port", "9465",
              "--metrics-address", "0.0.0.0"]
    healthcheck:
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "victim",
             "--connect", "tcp/router:7447"]

  env:
    volumes: !reset []
    command: ["node", "env", "--run-id", "run-0", "--domain", "cartpole", "--episodes", "10",
              "--await", "proxy,victim,monitor", "--connect", "tcp/router:7447"]

  # `docker compose -f docker-compose.yml -f docker-compose.dev.yml --profile mesh up`: a second
  # router meshed with the first (it connects to it, retrying), and a second pool member on it.
  # Nodes may connect to either router.
  router-2:
    build: .
    image: rlguard:latest
    user: "${RLGUARD_UID:-10001}:${RLGUARD_GID:-10001}"
    profiles: ["mesh"]
    restart: unless-stopped
    depends_on:
      router: {condition: service_healthy}
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/router:7447"]
    ports: ["127.0.0.1:7448:7447"]

  monitor-2:
    build: .
    image: rlguard:latest
    user: "${RLGUARD_UID:-10001}:${RLGUARD_GID:-10001}"
    profiles: ["mesh"]
    restart: unless-stopped
    depends_on:
      router-2: {condition: service_started}
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router-2:7447", "--share-runs", "--member-id", "monitor-2"]
