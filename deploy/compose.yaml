# ComDrive across containers: a pinned zenohd router that speaks mutual TLS only and lets each
# service publish only its own keys of its own vehicle (deploy/zenoh-router-tls.json5), the four
# services as TLS clients of it, and Ollama with a GPU serving Llama 3.2 Vision to the style service.
#   docker compose -f deploy/compose.yaml up
# First: the certificates in deploy/tls/ (deploy/README-security.md, "Certificates": a CA, the
# router's, one per service with CN comdrive-<service>.ego), and
#   docker compose -f deploy/compose.yaml exec ollama ollama pull llama3.2-vision:11b
# The router is reachable only inside the compose network: nothing is published on the host.
# tests/test_deploy.py keeps this file consistent with deploy/*.json5 and the CLI.
name: comdrive

x-service: &service
  image: comdrive:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  user: "10001:10001"   # the image's comdrive user, never root
  environment:
    ZENOH_CONFIG: /app/deploy/zenoh-client-tls.json5
  depends_on: [zenohd]
  restart: "no"

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    user: "10001:10001"
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router-tls.json5:/etc/zenoh/router.json5:ro
      - ./tls/ca.pem:/etc/comdrive/tls/ca.pem:ro
      - ./tls/router.pem:/etc/comdrive/tls/router.pem:ro
      - ./tls/router-key.pem:/etc/comdrive/tls/router-key.pem:ro

  planner:
    <<: *service
    command: ["planner", "--planner", "fts", "--threads", "2", "--zenoh-connect", "tls/zenohd:7447"]
    volumes:
      - ./tls/ca.pem:/etc/comdrive/tls/ca.pem:ro
      - ./tls/planner.pem:/etc/comdrive/tls/service.pem:ro
      - ./tls/planner-key.pem:/etc/comdrive/tls/service-key.pem:ro

  style:
    <<: *service
    depends_on: [zenohd, ollama]
    command: ["style", "--backend", "ollama://ollama:11434/llama3.2-vision:11b", "--timeout-s", "30",
              "--zenoh-connect", "tls/zenohd:7447"]
    volumes:
      - ./tls/ca.pem:/etc/comdrive/tls/ca.pem:ro
      - ./tls/style.pem:/etc/comdrive/tls/service.pem:ro
      - ./tls/style-key.pem:/etc/comdrive/tls/service-key.pem:ro

  viz:
    <<: *service
    command: ["viz", "--save", "/app/runs/compose/recording.rrd", "--zenoh-connect", "tls/zenohd:7447"]
    volumes:
      - ../runs:/app/runs   # writable by uid 10001: mkdir -p runs/compose && chown 10001 runs/compose
      - ./tls/ca.pem:/etc/comdrive/tls/ca.pem:ro
      - ./tls/viz.pem:/etc/comdrive/tls/service.pem:ro
      - ./tls/viz-key.pem:/etc/comdrive/tls/service-key.pem:ro

  sim:
    <<: *service
    depends_on: [zenohd, planner, style, viz]
    command: ["sim", "--scenario", "highway-4-2.0", "--duration", "30", "--wait-for", "planner,style,viz",
              "--zenoh-connect", "tls/zenohd:7447"]
    volumes:
      - ./tls/ca.pem:/etc/comdrive/tls/ca.pem:ro
      - ./tls/sim.pem:/etc/comdrive/tls/service.pem:ro
      - ./tls/sim-key.pem:/etc/comdrive/tls/service-key.pem:ro

  ollama:
    # Ollama's own image, as it ships (it keeps its models under /root/.ollama): not on the bus,
    # reached only by the style container inside the compose network, nothing published.
    image: ollama/ollama:0.13.0
    volumes:
      - ollama:/root/.ollama
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  ollama: {}
