# Tern SITL in containers: the plant and the autopilot on a private simulation network
# (fixed addresses: the scratch images have no resolver), and the autopilot's GCS port
# published on the host's loopback. Configure with environment variables:
#   TERN_SCENARIO  scenario file name in sitl/scenarios (default paper-1.toml)
#   TERN_SEED      run seed (default 0)
#   TERN_GCS_PORT  host UDP port of the GCS link (default 14550)
#   TERN_SIGNING_PASSPHRASE  MAVLink 2 signing on the GCS link with SHA-256 of this
#                  passphrase (unset or empty: no signing); timestamps persist in /data
version: "2.4"
services:
  autopilot:
    image: tern-autopilot:local
    command:
      - --scenario
      - /scenarios/${TERN_SCENARIO:-paper-1.toml}
      - --seed
      - "${TERN_SEED:-0}"
      - --mode
      - realtime
      - --plant
      - udpin:0.0.0.0:14560
      - --gcs
      - udpin:0.0.0.0:18570
      - --params
      - /data/params.toml
      - --signing-passphrase=${TERN_SIGNING_PASSPHRASE:-}
      - --signing-state
      - /data/signing.json
    healthcheck:
      test:
        - CMD
        - /tern-autopilot
        - --health
        - udpout:127.0.0.1:18570
        - --signing-passphrase=${TERN_SIGNING_PASSPHRASE:-}
      interval: 2s
      timeout: 3s
      retries: 3
    restart: always
    volumes:
      - autopilot-data:/data
    networks:
      simnet:
        ipv4_address: 172.28.10.3
      gcsnet:
        ipv4_address: 172.28.11.3
    ports:
      - "127.0.0.1:${TERN_GCS_PORT:-14550}:18570/udp"
  plant:
    image: tern-plant:local
    command:
      - --scenario
      - /scenarios/${TERN_SCENARIO:-paper-1.toml}
      - --seed
      - "${TERN_SEED:-0}"
      - --mode
      - realtime
      - --forever
      - --autopilot
      - udpout:172.28.10.3:14560
      - --bind
      - udpin:0.0.0.0:0
    restart: "no"
    networks:
      simnet:
        ipv4_address: 172.28.10.2
networks:
  simnet:
    internal: true
    ipam:
      config:
        - subnet: 172.28.10.0/24
  gcsnet:
    ipam:
      config:
        - subnet: 172.28.11.0/24
volumes:
  autopilot-data:
