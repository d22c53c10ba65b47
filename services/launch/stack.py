"""The stack file (`deploy/stack.toml`): which services `comdrive up` starts, validated.

A bad file fails with one line naming the file, the entry and the problem.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

SERVICES = ("sim", "planner", "style", "viz")
DEFAULT_STACK = Path(__file__).resolve().parents[2] / "deploy" / "stack.toml"


class StackError(ValueError):
    """Invalid stack file; the message is one line."""


@dataclasses.dataclass(frozen=True)
class ServiceSpec:
    name: str
    args: tuple[str, ...] = ()
    required: bool = True


@dataclasses.dataclass(frozen=True)
class Stack:
    listen: str
    ready_timeout_s: float
    services: tuple[ServiceSpec, ...]

    def names(self) -> list[str]:
        return [s.name for s in self.services]

    def without(self, name: str) -> Stack:
        return dataclasses.replace(self, services=tuple(s for s in self.services if s.name != name))

    def get(self, name: str) -> ServiceSpec | None:
        return next((s for s in self.services if s.name == name), None)


def parse(text: str, source: str = "<stack>") -> Stack:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise StackError(f"{source}: not valid TOML: {err}") from None
    unknown = set(data) - {"launcher", "service"}
    if unknown:
        raise StackError(f"{source}: unknown section(s) {sorted(unknown)}; valid: launcher, service")
    launcher = data.get("launcher", {})
    if not isinstance(launcher, dict):
        raise StackError(f"{source}: [launcher] must be a table")
    bad = set(launcher) - {"listen", "ready_timeout_s"}
    if bad:
        raise StackError(f"{source}: [launcher] unknown key(s) {sorted(bad)}; valid: listen, ready_timeout_s")
    listen = launcher.get("listen", "tcp/127.0.0.1:7447")
    if not isinstance(listen, str) or "/" not in listen:
        raise StackError(f"{source}: [launcher] listen must be an endpoint like tcp/127.0.0.1:7447, got {listen!r}")
    timeout = launcher.get("ready_timeout_s", 60)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout < math.inf:
        raise StackError(f"{source}: [launcher] ready_timeout_s must be a positive number, got {timeout!r}")
    entries = data.get("service", [])
    if not isinstance(entries, list):
        raise StackError(f"{source}: service must be [[service]] tables, got {type(entries).__name__}")
    if not entries:
        raise StackError(f"{source}: needs at least one [[service]] entry")
    services: list[ServiceSpec] = []
    for i, entry in enumerate(entries):
        where = f"{source}: [[service]] #{i + 1}"
        if not isinstance(entry, dict):
            raise StackError(f"{where} must be a table")
        bad = set(entry) - {"name", "args", "required"}
        if bad:
            raise StackError(f"{where}: unknown key(s) {sorted(bad)}; valid: name, args, required")
        name = entry.get("name")
        if name not in SERVICES:
            raise StackError(f"{where}: unknown service {name!r}; valid: {', '.join(SERVICES)}")
        if name in (s.name for s in services):
            raise StackError(f"{where}: service {name!r} listed twice")
        args = entry.get("args", [])
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise StackError(f"{where} ({name}): args must be a list of strings")
        required = entry.get("required", True)
        if not isinstance(required, bool):
            raise StackError(f"{where} ({name}): required must be true or false")
        services.append(ServiceSpec(name=name, args=tuple(args), required=required))
    if "sim" not in (s.name for s in services):
        raise StackError(f"{source}: the stack needs a sim service")
    return Stack(listen=listen, ready_timeout_s=float(timeout), services=tuple(services))


def load(path: Path | str | None = None) -> Stack:
    path = Path(path) if path else DEFAULT_STACK
    if not path.is_file():
        raise StackError(f"stack file {str(path)!r} not found")
    return parse(path.read_text(), str(path))
