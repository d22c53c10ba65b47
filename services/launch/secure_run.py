"""`comdrive up`'s trust on the bus: the run's identities and zenoh configs, the refusals every
part of the stack reports, and whether they say that someone tampered with the run (see
docs/design/bus.md, "Trust on the bus"; the identities and rules: services.common.bus.trust)."""

from __future__ import annotations

import collections
from pathlib import Path

from services.common.bus import trust


#: What a sim may turn away in a run nobody tampered with: an answer to an earlier step (a
#: re-sent scene answered twice) or to the previous episode's last scene (which the sim publishes
#: and does not wait on).
BENIGN_REFUSALS = frozenset({"control_stale", "control_previous_episode"})


def refusals(reports: list[dict], planner: dict[str, int], launcher: dict[str, dict[str, int]]) -> dict:
    """What each part of the stack turned away over the run, and whether any of it says that
    someone tampered with the run (anything but :data:`BENIGN_REFUSALS`)."""
    sim = sum((collections.Counter(r.get("refused", {})) for r in reports), collections.Counter())
    seen = {f"{key} {kind}": n for key, kinds in launcher.items() for kind, n in kinds.items() if kind != "overflow"}
    suspicious = {f"sim {k}": n for k, n in sim.items() if k not in BENIGN_REFUSALS and n}
    suspicious.update({f"planner {k}": n for k, n in planner.items() if n})
    suspicious.update({f"launcher {k}": n for k, n in seen.items() if n})
    return {"refused": {"sim": dict(sim), "planner": dict(planner), "launcher": seen},
            "tampered": bool(suspicious), "tamper_evidence": suspicious}


def secure_bus(directory: Path, vehicle: str, services: list[str], endpoint: str) -> tuple[str, dict[str, Path]]:
    """Identities and zenoh configs of one run (:mod:`services.common.bus.trust`): the TLS
    endpoint the launcher listens on, and a config file per role (the services, ``launcher``,
    ``monitor`` for read-only tools and ``passenger`` for `comdrive prefer`), each under ``directory``
    (0700, files 0600)."""
    endpoint = trust.tls_endpoint(endpoint)
    roles = [*services, "launcher", "monitor", "passenger"]
    identities = trust.make_identities(directory, vehicle, roles)
    configs = {}
    for role, identity in identities.items():
        if role == "launcher":
            configs[role] = identity.write_config(directory / f"{role}.json5", listen=[endpoint])
        else:  # a service listens on a port of its own (peers link directly), a monitor only connects
            listen = ["tls/127.0.0.1:0"] if role in services else []
            configs[role] = identity.write_config(directory / f"{role}.json5", listen=listen, connect=[endpoint])
    return endpoint, configs


def bus_report(secure: bool, vehicle: str, configs: dict[str, Path], configured: bool = False) -> dict:
    """The summary's ``bus``: authenticated (this run's identities) or not, and how."""
    if not secure:
        return {"authenticated": False, "transport": "your zenoh config" if configured else "plain tcp"}
    return {"authenticated": True, "transport": "tls, mutual (per-run CA)", "access_control": "deny by default",
            "identities": {role: trust.common_name(role, vehicle) for role in configs}}


def trust_line(summary: dict) -> str:
    """The summary's line on the bus and on what was refused."""
    bus = summary["bus"]
    line = ("bus: mutual TLS, per-run identities, each service its own keys" if bus["authenticated"]
            else "bus: NOT authenticated (plain or user-configured zenoh)")
    if summary["tampered"]:
        evidence = ", ".join(f"{k} {n}" for k, n in sorted(summary["tamper_evidence"].items()))
        return f"{line}\nTAMPERED: messages refused ({evidence}); no episode counts as a success"
    return f"{line}; nothing refused"


def own_config(configs: dict[str, Path], name: str) -> list[str]:
    """The ``--zenoh-config`` arguments of service ``name`` (none on a plain bus)."""
    return ["--zenoh-config", str(configs[name])] if name in configs else []


def secrets_to_env(name: str, args: list[str]) -> tuple[list[str], dict[str, str]]:
    """The style's backend URL moves from its arguments to its environment
    (``services.style.service.ENV_BACKEND``): a command line is readable by every local user."""
    if name != "style" or "--backend" not in args:
        return args, {}
    from services.style.service import ENV_BACKEND

    i = args.index("--backend")
    url = args[i + 1] if i + 1 < len(args) else ""
    return args[:i] + args[i + 2:], {ENV_BACKEND: url}
