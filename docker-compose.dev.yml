# The OPEN dev profile, for a laptop only: no authentication, no access control. Anyone who
# reaches the router can publish anything, alarms and controls included (a forged alarm halts
# the victim; forged scores take it over). The router is still published on loopback only.
#   docker compose -f docker-compose.yml -f docker-compose.dev.yml up
# No credentials are needed; no secrets are mounted.
services:
  router:
    command: ["-c", "/cfg/config/router-dev.json5", "--listen", "tcp/0.0.0.0:7447"]
    volumes: !reset ["./config:/cfg/config:ro"]

  monitor:
    volumes: !reset []
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router:7447", "--metrics-port", "9464",
              "--metrics-address", "0.0.0.0"]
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
