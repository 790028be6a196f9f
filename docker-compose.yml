# The rlguard system as containers: the official zenoh router, the four nodes as its clients.
# `docker compose up` runs CartPole with the uniform attack from episode 5; the monitor watches
# every run on the bus (`--run-id '*'`), so more agents can join with their own run ids.
# Dev profile: no authentication. For the secure profile (usrpwd + access control), make
# credentials with `rlguard certs --out secrets`, then
# `docker compose -f docker-compose.yml -f docker-compose.secure.yml up`.
x-node: &node
  build: .
  image: rlguard:latest
  restart: on-failure
  depends_on:
    router: {condition: service_healthy}

x-node-health: &node-health
  interval: 10s
  timeout: 8s
  retries: 3
  start_period: 30s

services:
  router:
    # The version matches the eclipse-zenoh Python package the nodes use.
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/cfg/config/router-dev.json5"]
    working_dir: /cfg
    volumes: ["./config:/cfg/config:ro"]
    ports: ["127.0.0.1:7447:7447"]
    restart: unless-stopped
    healthcheck:
      test: ["CMD-SHELL", "netstat -ltn | grep -q ':7447 '"]
      interval: 5s
      timeout: 3s
      retries: 12

  monitor:
    <<: *node
    restart: unless-stopped
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router:7447", "--metrics-port", "9464",
              "--metrics-address", "0.0.0.0"]
    healthcheck:
      <<: *node-health
      test: ["CMD", "rlguard", "alive", "--run-id", "*", "--nodes", "monitor",
             "--connect", "tcp/router:7447"]

  proxy:
    <<: *node
    command: ["node", "proxy", "--run-id", "run-0", "--domain", "cartpole", "--attack", "uniform",
              "--attack-from-episode", "5", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *node-health
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "proxy",
             "--connect", "tcp/router:7447"]

  victim:
    <<: *node
    command: ["node", "victim", "--run-id", "run-0", "--domain", "cartpole",
              "--on-monitor-loss", "halt", "--connect", "tcp/router:7447", "--metrics-port", "9465",
              "--metrics-address", "0.0.0.0"]
    healthcheck:
      <<: *node-health
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "victim",
             "--connect", "tcp/router:7447"]

  env:
    <<: *node
    depends_on:
      router: {condition: service_healthy}
      monitor: {condition: service_healthy}
      proxy: {condition: service_healthy}
      victim: {condition: service_healthy}
    command: ["node", "env", "--run-id", "run-0", "--domain", "cartpole", "--episodes", "10",
              "--await", "proxy,victim,monitor", "--connect", "tcp/router:7447"]

  # Scrapes the monitor's and the victim's /metrics (deploy/prometheus.yml); the Grafana
  # dashboard deploy/grafana-dashboard.json reads this Prometheus.
  prometheus:
    image: prom/prometheus:v3.5.0
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes: ["./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:9090:9090"]
    restart: unless-stopped
