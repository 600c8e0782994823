"""`nbx-edge` command line. Each command imports its module lazily, so `--help` is instant.

Commands own their options here and delegate all work to one module each:
dump-config -> nbx_edge.config, bench -> nbx_edge.bench, run -> nbx_edge.run,
poses -> nbx_edge.mavlink.poses, demo -> nbx_edge.demo, eval -> nbx_edge.eval.
"""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.splitlines()[0])
