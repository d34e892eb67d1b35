# The full stack in containers: `docker compose up`, more drones with `docker compose up --scale sim=4`.
# Every service is a client of the zenoh router, reached by explicit endpoint: multicast scouting does
# not cross container networks, so it is off everywhere (AEROTWIN_NO_MULTICAST_SCOUTING in the image).
name: aerotwin

# Each service has its own image, built from the one Dockerfile with its extra (EXTRA): a sim image carries no
# torch, a viewer image no open3d.
x-service: &service
  restart: unless-stopped
  depends_on: [router]
  # healthy while this container's service heartbeats through the router (`aerotwin healthcheck`: one heartbeat
  # of an instance named after this container's hostname within 5 s); the router image has no Python to check it
  healthcheck:
    test: ["CMD", "aerotwin", "healthcheck", "--max-age-s", "5"]
    interval: 15s
    timeout: 10s
    retries: 3
    start_period: 60s

x-secure: &secure
  profiles: [secure]
  restart: unless-stopped
  depends_on: [router-secure]

services:
  router:
    image: eclipse/zenoh:1.10.2   # the router version matches the Python binding (eclipse-zenoh==1.10.2)
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
    restart: unless-stopped

  sim:
    <<: *service
    image: aerotwin-sim:0.1.0
    build: {context: ., args: {EXTRA: sim}}
    command: ["sim", "--run", "lockstep"]
    environment:
      AEROTWIN_CONNECT: tcp/router:7447
      AEROTWIN_FLEET: city
      AEROTWIN_DRONE: auto        # each replica names itself after its container: --scale sim=N gives N drones
      AEROTWIN_CITY_SEED: "7"
      AEROTWIN_LIDAR: paper       # the committed policy was trained on the paper LiDAR with altitude lock
      AEROTWIN_ALTITUDE_LOCK: "true"

  processor:
    <<: *service
    image: aerotwin-processor:0.1.0
    build: {context: ., args: {EXTRA: processor}}
    command: ["processor"]
    environment:
      AEROTWIN_CONNECT: tcp/router:7447
      AEROTWIN_FLEET: city
      AEROTWIN_STORE: /data/store
    volumes: ["map-store:/data/store"]

  trainer:
    <<: *service
    image: aerotwin-trainer:0.1.0
    build: {context: ., args: {EXTRA: trainer}}
    command: ["trainer", "--deploy", "/app/services/trainer/checkpoints/dqn.pt"]
    environment:
      AEROTWIN_CONNECT: tcp/router:7447
      AEROTWIN_FLEET: city
      AEROTWIN_DRONE: ""          # empty: serve every drone of the fleet, however many sims are scaled up
    volumes: ["checkpoints:/data/checkpoints"]

  recon:
    <<: *service
    image: aerotwin-recon:0.1.0
    build: {context: ., args: {EXTRA: recon}}
    command: ["recon"]
    environment:
      AEROTWIN_CONNECT: tcp/router:7447
      AEROTWIN_FLEET: city

  viewer:
    <<: *service
    image: aerotwin-viewer:0.1.0
    build: {context: ., args: {EXTRA: viewer}}
    command: ["viewer", "--port", "8080"]
    environment:
      AEROTWIN_CONNECT: tcp/router:7447
      AEROTWIN_FLEET: city
    ports: ["8080:8080"]

  # --- The secure profile (README, "Secure bus"): the same stack over mutual TLS with access control by
  # certificate, default deny. Make the certificates first, valid for the router's name on this network:
  #   aerotwin certs var/certs --drones d0,d1 --san router-secure
  # then `docker compose build && docker compose up viewer-secure` starts it (the viewer and everything it depends
  # on, this profile only; the images are the plain services' own).
  # Each container gets only its own key and certificate, and the CA, as secrets under /certs.
  router-secure:
    <<: *secure
    depends_on: []
    image: aerotwin-processor:0.1.0   # any aerotwin image: `aerotwin router` with the access control from acl.py
    command: ["router", "--listen", "tls/0.0.0.0:7447"]
    environment: {AEROTWIN_MODE: router, AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: router,
                  AEROTWIN_DRONES: "d0,d1"}
    secrets: [{source: ca, target: /certs/ca.pem}, {source: router-cert, target: /certs/router.pem},
              {source: router-key, target: /certs/router.key}]
    ports: ["7447:7447"]

  sim-d0-secure: &sim-secure
    <<: *secure
    image: aerotwin-sim:0.1.0
    command: ["sim", "--run", "lockstep"]
    environment: {AEROTWIN_CONNECT: "tls/router-secure:7447", AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: drone-d0,
                  AEROTWIN_DRONE: d0, AEROTWIN_INSTANCE: d0, AEROTWIN_FLEET: city, AEROTWIN_CITY_SEED: "7"}
    secrets: [{source: ca, target: /certs/ca.pem}, {source: drone-d0-cert, target: /certs/drone-d0.pem},
              {source: drone-d0-key, target: /certs/drone-d0.key}]

  sim-d1-secure:
    <<: *sim-secure
    environment: {AEROTWIN_CONNECT: "tls/router-secure:7447", AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: drone-d1,
                  AEROTWIN_DRONE: d1, AEROTWIN_INSTANCE: d1, AEROTWIN_FLEET: city, AEROTWIN_CITY_SEED: "7"}
    secrets: [{source: ca, target: /certs/ca.pem}, {source: drone-d1-cert, target: /certs/drone-d1.pem},
              {source: drone-d1-key, target: /certs/drone-d1.key}]

  processor-secure:
    <<: *secure
    image: aerotwin-processor:0.1.0
    command: ["processor"]
    environment: {AEROTWIN_CONNECT: "tls/router-secure:7447", AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: processor,
                  AEROTWIN_FLEET: city, AEROTWIN_STORE: /data/store}
    volumes: ["map-store:/data/store"]
    secrets: [{source: ca, target: /certs/ca.pem}, {source: processor-cert, target: /certs/processor.pem},
              {source: processor-key, target: /certs/processor.key}]

  trainer-secure:
    <<: *secure
    image: aerotwin-trainer:0.1.0
    command: ["trainer", "--deploy", "/app/services/trainer/checkpoints/dqn.pt"]
    environment: {AEROTWIN_CONNECT: "tls/router-secure:7447", AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: trainer,
                  AEROTWIN_FLEET: city, AEROTWIN_DRONE: ""}
    secrets: [{source: ca, target: /certs/ca.pem}, {source: trainer-cert, target: /certs/trainer.pem},
              {source: trainer-key, target: /certs/trainer.key}]

  recon-secure:
    <<: *secure
    image: aerotwin-recon:0.1.0
    command: ["recon"]
    environment: {AEROTWIN_CONNECT: "tls/router-secure:7447", AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: recon,
                  AEROTWIN_FLEET: city}
    secrets: [{source: ca, target: /certs/ca.pem}, {source: recon-cert, target: /certs/recon.pem},
              {source: recon-key, target: /certs/recon.key}]

  viewer-secure:
    <<: *secure
    image: aerotwin-viewer:0.1.0
    command: ["viewer", "--port", "8080"]
    depends_on: [router-secure, sim-d0-secure, sim-d1-secure, processor-secure, trainer-secure, recon-secure]
    environment: {AEROTWIN_CONNECT: "tls/router-secure:7447", AEROTWIN_CERTS: /certs, AEROTWIN_IDENTITY: viewer,
                  AEROTWIN_FLEET: city}
    secrets: [{source: ca, target: /certs/ca.pem}, {source: viewer-cert, target: /certs/viewer.pem},
              {source: viewer-key, target: /certs/viewer.key}]
    ports: ["8080:8080"]

volumes:
  map-store:
  checkpoints:

secrets:   # from `aerotwin certs var/certs --drones d0,d1 --san router-secure`; used by the secure profile only
  ca: {file: ./var/certs/ca.pem}
  router-cert: {file: ./var/certs/router.pem}
  router-key: {file: ./var/certs/router.key}
  drone-d0-cert: {file: ./var/certs/drone-d0.pem}
  drone-d0-key: {file: ./var/certs/drone-d0.key}
  drone-d1-cert: {file: ./var/certs/drone-d1.pem}
  drone-d1-key: {file: ./var/certs/drone-d1.key}
  processor-cert: {file: ./var/certs/processor.pem}
  processor-key: {file: ./var/certs/processor.key}
  trainer-cert: {file: ./var/certs/trainer.pem}
  trainer-key: {file: ./var/certs/trainer.key}
  recon-cert: {file: ./var/certs/recon.pem}
  recon-key: {file: ./var/certs/recon.key}
  viewer-cert: {file: ./var/certs/viewer.pem}
  viewer-key: {file: ./var/certs/viewer.key}
