# The rlguard system as containers: one router, the four nodes as its clients.
# `docker compose up` runs CartPole with the uniform attack from episode 5; the monitor watches
# every run on the bus (`--run-id '*'`), so more agents can join with their own run ids.
x-node: &node
  build: .
  image: rlguard:latest
  depends_on: [router]
  restart: "no"

services:
  router:
    build: .
    image: rlguard:latest
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]

  monitor:
    <<: *node
    command: ["node", "monitor", "--run-id", "*", "--partition", "monitor/partitions/cartpole.npz",
              "--connect", "tcp/router:7447"]

  proxy:
    <<: *node
    command: ["node", "proxy", "--run-id", "run-0", "--domain", "cartpole", "--attack", "uniform",
              "--attack-from-episode", "5", "--connect", "tcp/router:7447"]

  victim:
    <<: *node
    command: ["node", "victim", "--run-id", "run-0", "--domain", "cartpole",
              "--connect", "tcp/router:7447"]

  env:
    <<: *node
    depends_on: [router, monitor, proxy, victim]
    command: ["node", "env", "--run-id", "run-0", "--domain", "cartpole", "--episodes", "10",
              "--await", "proxy,victim,monitor", "--connect", "tcp/router:7447"]
