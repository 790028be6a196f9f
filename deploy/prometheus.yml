# Prometheus for docker-compose.yml: the monitor's and the victim's /metrics (--metrics-port).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: rlguard-monitor
    static_configs:
      - targets: ["monitor:9464"]
  - job_name: rlguard-victim
    static_configs:
      - targets: ["victim:9465"]
