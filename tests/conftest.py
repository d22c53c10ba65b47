import os
from pathlib import Path

# highway-env's pygame renderer wants an XDG runtime dir; never set SDL_VIDEODRIVER=dummy
# (every frame would come back as one flat colour).
os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)
