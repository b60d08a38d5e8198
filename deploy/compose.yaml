# Router mesh + service + plant + attacker + operator.  From the repository root:
#   docker compose -f deploy/compose.yaml up --build
# then: FMGUARD_URL=http://127.0.0.1:8000 fmguard streams
name: fmguard

x-fmguard: &fmguard
  image: fmguard:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 30s
  depends_on: [router-a, router-b]

services:
  router-a:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router-a.json5"]
    volumes: ["./zenoh:/etc/zenoh:ro"]
  router-b:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router-b.json5"]
    volumes: ["./zenoh:/etc/zenoh:ro"]

  service:
    <<: *fmguard
    command: ["serve", "-m", "client", "-e", "tcp/router-a:7447", "-e", "tcp/router-b:7447",
              "--db", "/var/lib/fmguard/fmguard.db", "--http-host", "0.0.0.0"]
    env_file: [fmguard.env]
    ports: ["127.0.0.1:8000:8000"]
    volumes: ["fmguard-data:/var/lib/fmguard"]

  plant:
    <<: *fmguard
    # publishes on fmguard/grid14/raw; the attacker relays it to .../measurements
    command: ["plant", "--model", "ieee14", "--stream", "grid14", "--rate", "50",
              "-m", "client", "-e", "tcp/router-b:7447", "-e", "tcp/router-a:7447"]

  attacker:
    <<: *fmguard
    # replay from k = 3000 (one minute in) to 3500; remove this service and give the plant
    # --direct for a deployment without an attacker
    command: ["attack", "--stream", "grid14", "--model", "ieee14",
              "--kind", "replay", "--start", "3000", "--stop", "3500",
              "-m", "client", "-e", "tcp/router-a:7447", "-e", "tcp/router-b:7447"]

  operator:
    <<: *fmguard
    command: ["operator", "--stream", "grid14", "--model", "ieee14",
              "-m", "client", "-e", "tcp/router-b:7447", "-e", "tcp/router-a:7447"]

volumes:
  fmguard-data: {}
