# ComDrive across containers: a pinned zenohd router, the four services as zenoh clients of
# it, and Ollama with a GPU serving Llama 3.2 Vision to the style service.
#   docker compose -f deploy/compose.yaml up
# First time only: docker compose -f deploy/compose.yaml exec ollama ollama pull llama3.2-vision:11b
# tests/test_deploy.py keeps this file consistent with deploy/*.json5 and the CLI.
name: comdrive

x-service: &service
  image: comdrive:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  environment:
    ZENOH_CONFIG: /app/deploy/zenoh-client.json5
  depends_on: [zenohd]
  restart: "no"

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447"

  planner:
    <<: *service
    command: ["planner", "--planner", "fts", "--threads", "2", "--zenoh-connect", "tcp/zenohd:7447"]

  style:
    <<: *service
    depends_on: [zenohd, ollama]
    command: ["style", "--backend", "ollama://ollama:11434/llama3.2-vision:11b", "--timeout-s", "30",
              "--zenoh-connect", "tcp/zenohd:7447"]

  viz:
    <<: *service
    command: ["viz", "--save", "/app/runs/compose/recording.rrd", "--zenoh-connect", "tcp/zenohd:7447"]
    volumes:
      - ../runs:/app/runs

  sim:
    <<: *service
    depends_on: [zenohd, planner, style, viz]
    command: ["sim", "--scenario", "highway-4-2.0", "--duration", "30", "--wait-for", "planner,style,viz",
              "--zenoh-connect", "tcp/zenohd:7447"]

  ollama:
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
