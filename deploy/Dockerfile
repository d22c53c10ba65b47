# One image for every ComDrive service (`comdrive <service>` picks which). It runs as the
# unprivileged user comdrive (uid 10001), never as root; deploy/compose.yaml says so again.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 comdrive \
    && useradd --system --uid 10001 --gid 10001 --home-dir /app --no-create-home comdrive
WORKDIR /app
COPY . /app
# CPU build of torch first, pinned, so no dependency pulls a CUDA build.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir .
ENV XDG_RUNTIME_DIR=/tmp/xdg
USER 10001:10001
ENTRYPOINT ["comdrive"]
