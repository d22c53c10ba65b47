"""Hardening, untrusted files and payloads: a prompt template cannot leave its sandbox, an
oversized image is refused before it is decoded, and a malicious or tampered checkpoint never
runs and gets ONE clear line.
"""

from __future__ import annotations

import builtins
import math
import pickle
import random
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import httpx
import msgspec
import pytest
import torch

from services.common import bus as busmod
from services.common.contract.camera import MAX_IMAGE_BYTES, MAX_IMAGE_SIDE_PX, CameraFrame, jpeg_size
from services.style.backends import BackendError, MockBackend, OpenAIBackend
from services.style.prompting import DEFAULT_TEMPLATE_DIR, PromptBuilder, PromptTemplateError
from tests.conftest import jpeg_claiming, tiny_jpeg
from tests.hardening import MESSAGES, one_line, service_args


# --------------------------------------------------------------------- prompt sandbox
ESCAPES = {
    "mro_subclasses": ("{{ ''.__class__.__mro__[1].__subclasses__() }}",
                       "sandbox violation: access to attribute '__class__' of 'str' object is unsafe"),
    "cycler_globals": ("{{ cycler.__init__.__globals__ }}",
                       "sandbox violation: access to attribute '__init__'"),
    "joiner_os": ("{{ joiner.__init__.__globals__.os.system('touch {marker}') }}",
                  "sandbox violation: access to attribute '__init__'"),
    "private_attr": ("{{ self._TemplateReference__context }}",
                     "sandbox violation: access to attribute '_TemplateReference__context'"),
    "dunder_dict": ("{{ self.__dict__ }}", "sandbox violation: access to attribute '__dict__'"),
    "private_missing": ("{{ weights[0]._name }}", "undefined: 'dict object' has no attribute '_name'"),
    "bound_self": ("{{ {}.update.__self__ }}", "sandbox violation: access to attribute '__self__'"),
    "import_os": ("{% import os %}", "syntax error: expected token 'as'"),
    "import_file": ("{% import 'os' as os %}", "template 'os' not found: include and import may "
                                               "only name files inside"),
    "include_parent": ("{% include '../pyproject.toml' %}", "template '../pyproject.toml' not found"),
    "include_abs": ("{% include '/etc/passwd' %}", "template '/etc/passwd' not found"),
    # resource exhaustion: each would allocate a gigabyte or spin for minutes
    "repeat_string": ("{{ 'a' * 10**9 }}", "sandbox violation: repetition longer than 100000"),
    "repeat_list": ("{{ ([1] * 10**8)|length }}", "sandbox violation: repetition longer than 100000"),
    "huge_power": ("{{ 2 ** 100000000 }}", "sandbox violation: exponents above 64"),
    "center_filter": ("{{ 'a'|center(10**9) }}", "sandbox violation: numbers above 100000"),
    "center_method": ("{{ 'a'.center(10**9) }}", "sandbox violation: numbers above 100000"),
    "doubling": ("{% set s = namespace(v='ab') %}{% for i in range(40) %}{% set s.v = s.v ~ s.v %}"
                 "{% endfor %}{{ s.v|length }}", "sandbox violation: "),
    "doubling_set": ("{% set a = 'ab' %}" + "{% set a = a ~ a %}" * 40 + "{{ a|length }}",
                     "sandbox violation: values longer than 100000"),
    "format_width": ("{{ '%01000000000d' % 1 }}", "sandbox violation: format widths above 100000"),
    "format_method": ("{{ '{:>1000000000}'.format(1) }}", "sandbox violation: format widths above"),
    "format_filter": ("{{ '%01000000000d'|format(1) }}", "sandbox violation: format widths above"),
    "join_of_repeats": ("{{ (['a' * 99999] * 99999)|join }}",
                        "sandbox violation: repetition longer than 100000"),
    "join_of_a_generator": ("{{ range(1000)|map('string')|map('center', 99999)|join }}",
                            "sandbox violation: iterating past 100000 characters"),
    "method_join_of_a_generator": ("{{ ''.join(range(1000)|map('string')|map('center', 99999)) }}",
                                   "sandbox violation: iterating past 100000 characters"),
    "list_of_a_generator": ("{{ (range(1000)|map('string')|map('center', 99999)|list)|length }}",
                            "sandbox violation: iterating past 100000 characters"),
    "busy_loops": ("{% for a in [1] * 1000 %}{% for b in [1] * 1000 %}{% for c in [1] * 1000 %}"
                   "{% endfor %}{% endfor %}{% endfor %}", "sandbox violation: rendering took longer than 1 s"),
    "nested_ranges": ("{% for i in range(100000) %}{% for j in range(100000) %}{% endfor %}{% endfor %}",
                      "sandbox violation: range() calls of one render may yield at most 100000"),
}
INJECT_AT_LINE = 7  # a plain-text line of prompts/system.md.j2


@pytest.mark.parametrize("case", list(ESCAPES))
def test_prompt_template_cannot_escape_the_sandbox(case: str, tmp_path: Path) -> None:
    template, expected = ESCAPES[case]
    marker = tmp_path / "escaped"
    directory = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, directory)
    system = directory / "system.md.j2"
    lines = system.read_text().splitlines()
    lines.insert(INJECT_AT_LINE - 1, "Note: " + template.replace("{marker}", str(marker)))
    system.write_text("\n".join(lines) + "\n")
    with pytest.raises(PromptTemplateError) as err:
        PromptBuilder(directory).render_system()
    message = one_line(str(err.value))
    assert message.startswith(f"{system}:{INJECT_AT_LINE}: "), message  # file and line
    assert err.value.file == str(system) and err.value.line == INJECT_AT_LINE
    assert expected in message, message
    assert not marker.exists()


def test_prompt_longer_than_the_limit_is_one_line(tmp_path: Path) -> None:
    directory = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, directory)
    system = directory / "system.md.j2"
    # few loop turns of a long literal: the size limit trips, not the render-time one (a slow machine)
    system.write_text(system.read_text() + "{% for i in range(1100) %}" + "0123456789" * 10 + "{% endfor %}\n")
    with pytest.raises(PromptTemplateError) as err:
        PromptBuilder(directory).render_system()
    assert one_line(str(err.value)) == (
        f"{system}: sandbox violation: rendered prompt has more than 100000 characters")


# ---------------------------------------------------------------------- image limits


def test_jpeg_size_reads_the_header_only() -> None:
    jpeg = tiny_jpeg(16, 12)
    assert jpeg_size(jpeg) == (16, 12)
    assert jpeg_size(jpeg_claiming(jpeg, 60000, 2)) == (60000, 2)
    assert jpeg_size(b"\xff\xd8" + bytes(range(256))) is None  # not a real header: unknown
    assert jpeg_size(b"PNG") is None and jpeg_size(jpeg[:20]) is None


def test_oversized_camera_frame_rejected_with_one_line() -> None:
    jpeg = tiny_jpeg()
    limit_mib = MAX_IMAGE_BYTES // 2**20
    cases = [
        (dict(jpeg=jpeg + bytes(MAX_IMAGE_BYTES)), f"over the {limit_mib} MiB image limit"),
        (dict(width=MAX_IMAGE_SIDE_PX + 1), f"over the {MAX_IMAGE_SIDE_PX} px a side image limit"),
        (dict(height=60000), "60000 is over the 4096 px a side"),
        (dict(jpeg=jpeg_claiming(jpeg, 60000, 60000)), "60000x60000 px, over the 4096 px a side"),
    ]
    base = dict(step=1, sim_time_s=0.1, jpeg=jpeg, width=16, height=12)
    for change, expected in cases:
        with pytest.raises(ValueError) as err:
            CameraFrame(**{**base, **change})
        assert expected in one_line(str(err.value)), err.value
        # the same frame arriving on the bus is dropped as invalid, with that reason
        payload = msgspec.msgpack.encode({**base, **change})
        with pytest.raises(busmod.DecodeFailure) as failure:
            busmod.decode(CameraFrame, payload, busmod.encoding_tag(CameraFrame))
        assert failure.value.kind == "invalid" and expected in failure.value.detail
    at_limit = jpeg_claiming(jpeg, MAX_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX)  # inclusive
    assert CameraFrame(**{**base, "jpeg": at_limit, "width": 4096, "height": 4096})


def test_oversized_backend_image_rejected_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    jpeg = tiny_jpeg()
    decoded: list[int] = []
    real_imdecode = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real_imdecode(*a))
    sent: list[httpx.Request] = []
    openai = OpenAIBackend("http://vlm.invalid/v1", "m")
    openai._client = httpx.Client(transport=httpx.MockTransport(lambda r: sent.append(r)))
    for backend in (MockBackend(), openai):
        for image, expected in ((jpeg_claiming(jpeg, 5000, 5000), "5000x5000 px, over the 4096 px"),
                                (jpeg + bytes(MAX_IMAGE_BYTES), "MiB image limit")):
            with pytest.raises(BackendError) as err:
                backend.ask(image, MESSAGES, {}, 1.0)
            assert err.value.code == "image" and expected in one_line(str(err.value))
    assert not decoded and not sent  # refused before any decoding or request
    assert MockBackend().ask(jpeg, MESSAGES, {}, 1.0).backend == "mock"  # a normal one passes


# ------------------------------------------------------------------------- checkpoints
TINY = dict(down_dims=(16, 32), time_embed_dim=16, scene_dim=16, history_dim=16, kinematics_dim=8,
            agent_embed_dim=16, attn_heads=2)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, torch.Tensor]]:
    from services.planner.diffusion.checkpoint import save_checkpoint
    from services.planner.diffusion.config import PlannerConfig
    from services.planner.diffusion.policy import DiffusionPlanner

    torch.manual_seed(0)
    model = DiffusionPlanner(PlannerConfig(**TINY))
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, model, data_hash="abc", metrics={"loss": 0.5})
    return path, {k: v.clone() for k, v in model.state_dict().items()}


class WritesAFile:
    """A pickle payload that creates ``path`` when unpickled (no shell involved)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (builtins.exec, (f"open({self.path!r}, 'w').write('pwned')",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_malicious_pickle_checkpoint_never_runs(tmp_path: Path) -> None:
    from services.planner.diffusion.checkpoint import CheckpointError, load_checkpoint

    marker = tmp_path / "pwned"
    payload = WritesAFile(marker)
    files = {
        "torch_zip": lambda p: torch.save({"format": payload}, p),
        "nested": lambda p: torch.save({"model": {"w": torch.zeros(1), "x": payload}}, p),
        "legacy_pickle": lambda p: p.write_bytes(pickle.dumps(payload)),
        "legacy_protocol_2": lambda p: p.write_bytes(pickle.dumps({"format": payload}, protocol=2)),
    }
    for name, write in files.items():
        path = tmp_path / f"{name}.pt"
        write(path)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(path)
        message = one_line(str(err.value))
        assert message.startswith(f"{path}: not a readable checkpoint"), message
        assert not marker.exists(), name
    pickle.loads((tmp_path / "legacy_pickle.pt").read_bytes())  # the payload is live:
    assert marker.read_text() == "pwned"  # plain pickle would have run it


def test_tampered_checkpoint_is_one_line(checkpoint: tuple[Path, dict], tmp_path: Path) -> None:
    from services.planner.diffusion.checkpoint import CheckpointError, load_checkpoint

    path, state = checkpoint
    data = path.read_bytes()
    rng = random.Random(5)
    outcomes = {"refused": 0, "identical": 0}
    for i in range(24):  # flipped bytes anywhere: refused, or (zip padding) the same model
        damaged = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            damaged[rng.randrange(len(damaged))] ^= 1 << rng.randrange(8)
        target = tmp_path / f"flip{i}.pt"
        target.write_bytes(bytes(damaged))
        try:
            model = load_checkpoint(target)
        except CheckpointError as err:
            assert one_line(str(err)).startswith(str(target))
            outcomes["refused"] += 1
            continue
        loaded = model.state_dict()
        assert loaded.keys() == state.keys()
        assert all(torch.equal(loaded[k], state[k]) for k in state)  # never a silently other model
        outcomes["identical"] += 1
    print(f"\nbyte flips: {outcomes}")
    assert outcomes["refused"] >= 18

    payload = torch.load(path, weights_only=True)

    def first_float(p: dict) -> torch.Tensor:
        return next(v for v in p["model"].values() if v.is_floating_point() and v.numel())

    edits: dict[str, Callable[[dict], object]] = {  # each returns what to save
        "missing key(s) model": lambda p: {k: v for k, v in p.items() if k != "model"},
        "expected a dict": lambda p: [1, 2],
        "'model' lacks tensor(s)": lambda p: {**p, "model": dict(list(p["model"].items())[1:])},
        "'model' has unexpected tensor(s) extra": lambda p: {
            **p, "model": {**p["model"], "extra": torch.zeros(1)}},
        "contains NaN or inf": lambda p: (first_float(p).fill_(math.inf), p)[1],
        "content hash mismatch": lambda p: {**p, "data_hash": "other"},
        "format_version 1 is not supported": lambda p: {**p, "format_version": 1},  # an older file
        "unknown config field": lambda p: {**p, "config": {**p["config"], "shell": "rm -rf /"}},
    }
    for expected, edit in edits.items():
        copy = {**payload, "model": {k: v.clone() for k, v in payload["model"].items()}}
        target = tmp_path / "edited.pt"
        torch.save(edit(copy), target)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(target)
        assert expected in one_line(str(err.value)), (expected, err.value)


def test_a_format_2_checkpoint_loads_with_the_centreline_its_data_had(checkpoint: tuple[Path, dict],
                                                                       tmp_path: Path) -> None:
    """A file written before ``lane_route`` (format 2) has no such config field: it loads with the
    centreline ahead running straight on past the lane's end, as its data was featurized; a
    format-3 file without the field is refused."""
    from services.planner.diffusion.checkpoint import CheckpointError, _content_hash, load_checkpoint

    path, _ = checkpoint
    payload = torch.load(path, weights_only=True)
    assert payload["format_version"] == 3 and payload["config"]["lane_route"] is True
    config = {k: v for k, v in payload["config"].items() if k != "lane_route"}
    digest = _content_hash(config, payload["data_hash"], payload["metrics"],
                           {"model": payload["model"], "normalizer": payload["normalizer"]})
    older = tmp_path / "format2.pt"
    torch.save({**payload, "format_version": 2, "config": config, "content_sha256": digest}, older)
    model = load_checkpoint(older)
    assert model.config.lane_route is False and model.config.feature_spec().lane_route is False
    torch.save({**payload, "config": config, "content_sha256": digest}, older)
    with pytest.raises(CheckpointError, match="missing config field.*lane_route"):
        load_checkpoint(older)


def test_planner_service_exits_with_one_line_on_a_bad_checkpoint(tmp_path: Path) -> None:
    from services.planner import service as planner_service

    evil = tmp_path / "evil.pt"
    marker = tmp_path / "pwned"
    torch.save({"format": WritesAFile(marker)}, evil)
    for path in (evil, tmp_path / "missing.pt"):
        args = service_args(planner_service, ["--planner", "diffusion", "--checkpoint", str(path)])
        with pytest.raises(SystemExit) as exc:
            planner_service.run(args)
        message = one_line(str(exc.value.code))
        assert message.startswith("comdrive planner: ") and str(path) in message, message
    assert not marker.exists()
