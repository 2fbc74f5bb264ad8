# A fleet of three vehicles in containers, as `tern fleet --count 3` starts them on a host:
# vehicle K (0, 1, 2) is system K + 1, with its own autopilot and plant (its own seed) on a
# private simulation network, its GCS port 18570 + K published on the host's loopback
# (TERN_GCS_PORT_K overrides). A station talks to each published port; every vehicle answers
# only what is addressed to its own system id. TERN_SCENARIO picks the scenario file.
version: "2.4"
services:
  autopilot-0:
    image: tern-autopilot:local
    command: [--scenario, "/scenarios/${TERN_SCENARIO:-paper-1.toml}", --mode, realtime, --instance, "0",
              --plant, "udpin:0.0.0.0:14560", --gcs, "udpin:0.0.0.0:18570"]
    restart: always
    networks:
      simnet:
        ipv4_address: 172.28.20.10
      gcsnet:
        ipv4_address: 172.28.21.10
    ports:
      - "127.0.0.1:${TERN_GCS_PORT_0:-18570}:18570/udp"
  plant-0:
    image: tern-plant:local
    command: [--scenario, "/scenarios/${TERN_SCENARIO:-paper-1.toml}", --mode, realtime, --forever,
              --instance, "0", --seed, "0", --autopilot, "udpout:172.28.20.10:14560",
              --bind, "udpin:0.0.0.0:0"]
    restart: "no"
    networks:
      simnet:
        ipv4_address: 172.28.20.20
  autopilot-1:
    image: tern-autopilot:local
    command: [--scenario, "/scenarios/${TERN_SCENARIO:-paper-1.toml}", --mode, realtime, --instance, "1",
              --plant, "udpin:0.0.0.0:14561", --gcs, "udpin:0.0.0.0:18571"]
    restart: always
    networks:
      simnet:
        ipv4_address: 172.28.20.11
      gcsnet:
        ipv4_address: 172.28.21.11
    ports:
      - "127.0.0.1:${TERN_GCS_PORT_1:-18571}:18571/udp"
  plant-1:
    image: tern-plant:local
    command: [--scenario, "/scenarios/${TERN_SCENARIO:-paper-1.toml}", --mode, realtime, --forever,
              --instance, "1", --seed, "1", --autopilot, "udpout:172.28.20.11:14561",
              --bind, "udpin:0.0.0.0:0"]
    restart: "no"
    networks:
      simnet:
        ipv4_address: 172.28.20.21
  autopilot-2:
    image: tern-autopilot:local
    command: [--scenario, "/scenarios/${TERN_SCENARIO:-paper-1.toml}", --mode, realtime, --instance, "2",
              --plant, "udpin:0.0.0.0:14562", --gcs, "udpin:0.0.0.0:18572"]
    restart: always
    networks:
      simnet:
        ipv4_address: 172.28.20.12
      gcsnet:
        ipv4_address: 172.28.21.12
    ports:
      - "127.0.0.1:${TERN_GCS_PORT_2:-18572}:18572/udp"
  plant-2:
    image: tern-plant:local
    command: [--scenario, "/scenarios/${TERN_SCENARIO:-paper-1.toml}", --mode, realtime, --forever,
              --instance, "2", --seed, "2", --autopilot, "udpout:172.28.20.12:14562",
              --bind, "udpin:0.0.0.0:0"]
    restart: "no"
    networks:
      simnet:
        ipv4_address: 172.28.20.22
networks:
  simnet:
    internal: true
    ipam:
      config:
        - subnet: 172.28.20.0/24
  gcsnet:
    ipam:
      config:
        - subnet: 172.28.21.0/24
