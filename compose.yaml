# The full stack in containers: `docker compose up`, more drones with `docker compose up --scale sim=4`.
# Every service is a client of the zenoh router, reached by explicit endpoint: multicast scouting does
# not cross container networks, so it is off everywhere (AEROTWIN_NO_MULTICAST_SCOUTING in the image).
name: aerotwin

# Each service has its own image, built from the one Dockerfile with its extra (EXTRA): a sim image carries no
# torch, a viewer image no open3d.
x-service: &service
  restart: unless-stopped
  depends_on: [router]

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

volumes:
  map-store:
  checkpoints:
