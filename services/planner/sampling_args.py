"""The diffusion proposer's sampling options on a command line (``comdrive eval``, ``open-loop``,
``planner``): the flags, and the typed :class:`~services.planner.diffusion_proposer.SamplingOptions`
they give. Below the command line only the options travel."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the proposer imports torch, which a command's --help need not load
    from services.planner.diffusion_proposer import SamplingOptions


def add_diffusion_arguments(parser: argparse.ArgumentParser, history: bool = True) -> None:
    """``--n-anchors``, ``--sampler``, ``--noise-scale``, ``--noise-per``, ``--no-escapes``,
    ``--no-slower-paths`` and,
    where a command keeps a history between cycles (``history``), ``--history-hold``."""
    parser.add_argument("--n-anchors", type=int, default=8, help="diffusion candidates per cycle")
    parser.add_argument("--sampler", choices=("ddim", "truncated"), default="ddim")
    parser.add_argument("--noise-scale", type=float, default=None,
                        help="diffusion start-noise standard deviation (default: the proposer's, 0.5)")
    parser.add_argument("--noise-per", choices=("episode", "cycle"), default=None,
                        help="draw the diffusion start noise once per episode (default) or every cycle")
    if history:
        parser.add_argument("--history-hold", type=int, default=None, metavar="STEPS",
                            help="refresh the diffusion history slots every STEPS cycles (default 5; 1: every cycle)")
    parser.add_argument("--no-escapes", action="store_true",
                        help="no MOBIL-gated lane-change escapes beside the diffusion candidates")
    parser.add_argument("--no-slower-paths", action="store_true",
                        help="where no diffusion candidate keeps the hard rule, take a braking fallback "
                             "without first offering the candidates' own paths driven slower")


def sampling_options(args: argparse.Namespace) -> SamplingOptions:
    """The options of :func:`add_diffusion_arguments` (with ``history``); one not given keeps
    its default. A bad value raises ValueError with one line."""
    from services.planner.diffusion_proposer import SamplingOptions

    return SamplingOptions().replace(
        n_anchors=args.n_anchors, mode=args.sampler, noise_scale=args.noise_scale, noise_per=args.noise_per,
        history_hold_steps=args.history_hold, escape_candidates=not args.no_escapes,
        slower_paths=not args.no_slower_paths)
