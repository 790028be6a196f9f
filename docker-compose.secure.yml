# Secure profile override: usrpwd authentication and the router's access control
# (config/router-secure.json5). Make the credentials first: `rlguard certs --out secrets`.
# `docker compose -f docker-compose.yml -f docker-compose.secure.yml up`
# Each node authenticates as its own identity; the healthchecks use the read-only `observer`.
x-secrets: &secrets ["./secrets:/secrets:ro"]

services:
  router:
    command: ["-c", "/cfg/config/router-secure.json5"]
    volumes: ["./config:/cfg/config:ro", "./secrets:/cfg/secrets:ro"]

  monitor:
    volumes: *secrets
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router:7447", "--profile", "secure",
              "--user", "monitor", "--password-file", "/secrets/monitor.password"]
    healthcheck:
      test: ["CMD", "rlguard", "alive", "--run-id", "*", "--nodes", "monitor",
             "--connect", "tcp/router:7447", "--profile", "secure", "--user", "observer",
             "--password-file", "/secrets/observer.password"]

  proxy:
    volumes: *secrets
    command: ["node", "proxy", "--run-id", "run-0", "--domain", "cartpole", "--attack", "uniform",
              "--attack-from-episode", "5", "--connect", "tcp/router:7447", "--profile", "secure",
              "--user", "proxy", "--password-file", "/secrets/proxy.password"]
    healthcheck:
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "proxy",
             "--connect", "tcp/router:7447", "--profile", "secure", "--user", "observer",
             "--password-file", "/secrets/observer.password"]

  victim:
    volumes: *secrets
    command: ["node", "victim", "--run-id", "run-0", "--domain", "cartpole",
              "--on-monitor-loss", "halt", "--connect", "tcp/router:7447", "--profile", "secure",
              "--user", "victim", "--password-file", "/secrets/victim.password"]
    healthcheck:
      test: ["CMD", "rlguard", "alive", "--run-id", "run-0", "--nodes", "victim",
             "--connect", "tcp/router:7447", "--profile", "secure", "--user", "observer",
             "--password-file", "/secrets/observer.password"]

  env:
    volumes: *secrets
    command: ["node", "env", "--run-id", "run-0", "--domain", "cartpole", "--episodes", "10",
              "--await", "proxy,victim,monitor", "--connect", "tcp/router:7447",
              "--profile", "secure", "--user", "env", "--password-file", "/secrets/env.password"]
