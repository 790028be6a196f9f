# The rlguard system as containers, secure profile: the official zenoh router enforcing the
# per-run access control of `rlguard acl`, the four nodes as its clients, each with its own
# identity. CartPole with the uniform attack from episode 5; the monitor watches every run
# (`--run-id '*'`, identity `monitor`); run-0's env, proxy and victim may put on run-0's keys only.
#
#   rlguard acl --out secrets --runs run-0 --listen tcp/0.0.0.0:7447 --router-dir /cfg/secrets
#   RLGUARD_UID=$(id -u) RLGUARD_GID=$(id -g) docker compose up
#
# The secrets are 0600 in 0700 folders, owned by whoever ran `rlguard acl`: the containers run
# as that (non-root) user to read them. Each service mounts only its own folder,
# ./secrets/<identity>; ./secrets/ca (the CA key, with --tls) is mounted by none. The router
# listens on all of the compose network's addresses (--listen above); the host publishes it on
# loopback only. The open dev profile, for a laptop: add `-f docker-compose.dev.yml`.
x-node: &node
  build: .
  image: rlguard:latest
  user: "${RLGUARD_UID:-10001}:${RLGUARD_GID:-10001}"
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
    user: "${RLGUARD_UID:-10001}:${RLGUARD_GID:-10001}"
    command: ["-c", "/cfg/secrets/router.json5"]
    working_dir: /cfg
    volumes: ["./secrets/router:/cfg/secrets:ro"]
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
    volumes: ["./secrets/monitor:/secrets:ro"]
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router:7447", "--metrics-port", "9464",
              "--metrics-address", "0.0.0.0", "--profile", "secure", "--user", "monitor",
              "--password-file", "/secrets/password"]
    healthcheck:
      <<: *node-health
      test: ["CMD", "rlguard", "alive", "--run-id", "*", "--nodes", "monitor",
             "--connect", "tcp/router:7447", "--profile", "secure", "--user", "monitor",
             "--password-file", "/secrets/password"]

  proxy:
    <<: *node
    volumes: ["./secrets/run-0.proxy:/secrets:ro"]
    command: ["node", "proxy", "--run-id", "run-0", "--domain", "cartpole", "--attack", "uniform",
              "--attack-from-episode", "5", "--connect", "tcp/router:7447",
              "--profile", "secure", "--user", "run-0.proxy", "--password-file", "/secrets/password"]
    healthcheck:
      <<: *node-health
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "proxy",
             "--connect", "tcp/router:7447", "--profile", "secure", "--user", "run-0.proxy",
             "--password-file", "/secrets/password"]

  victim:
    <<: *node
    volumes: ["./secrets/run-0.victim:/secrets:ro"]
    command: ["node", "victim", "--run-id", "run-0", "--domain", "cartpole",
              "--on-monitor-loss", "halt", "--connect", "tcp/router:7447", "--metrics-port", "9465",
              "--metrics-address", "0.0.0.0", "--profile", "secure", "--user", "run-0.victim",
              "--password-file", "/secrets/password"]
    healthcheck:
      <<: *node-health
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "victim",
             "--connect", "tcp/router:7447", "--profile", "secure", "--user", "run-0.victim",
             "--password-file", "/secrets/password"]

  env:
    <<: *node
    volumes: ["./secrets/run-0.env:/secrets:ro"]
    depends_on:
      router: {condition: service_healthy}
      monitor: {condition: service_healthy}
      proxy: {condition: service_healthy}
      victim: {condition: service_healthy}
    command: ["node", "env", "--run-id", "run-0", "--domain", "cartpole", "--episodes", "10",
              "--await", "proxy,victim,monitor", "--connect", "tcp/router:7447",
              "--profile", "secure", "--user", "run-0.env", "--password-file", "/secrets/password"]

  # Scrapes the monitor's and the victim's /metrics (deploy/prometheus.yml); the Grafana
  # dashboard deploy/grafana-dashboard.json reads this Prometheus.
  prometheus:
    image: prom/prometheus:v3.5.0
    user: "${RLGUARD_UID:-10001}:${RLGUARD_GID:-10001}"
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes: ["./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:9090:9090"]
    restart: unless-stopped
