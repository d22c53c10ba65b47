import os
from pathlib import Path

import pytest

# highway-env's pygame renderer wants an XDG runtime dir; never set SDL_VIDEODRIVER=dummy
# (every frame would come back as one flat colour).
os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)


@pytest.fixture
def one_torch_thread():
    """Run the test on one torch thread (the CI machine has two cores for everything)."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
