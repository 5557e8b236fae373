# CUDA world model: docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.cuda.yml up --build
# Rebuilds the world model's image with a CUDA torch and gives it one NVIDIA GPU.
services:
  worldmodel:
    image: particleformer:cuda
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
    environment:
      PF_MODE: client
      PF_CONNECT: '["tcp/zenoh:7447"]'
      PF_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
