"""``mcrl envs``: the environments mcrl knows (any finite Gymnasium env works too)."""

from __future__ import annotations

from rich.console import Console

from mcrl.cli import _render as out
from mcrl.cli._console import emit_json
from mcrl.cli._options import JsonFlag


def envs(json_output: JsonFlag = False) -> None:
    """List the environments mcrl knows (any finite Gymnasium env works too)."""
    from mcrl.envs._registry import list_environments

    entries = list_environments()
    if json_output:
        emit_json({"environments": [{"id": env_id, "summary": summary} for env_id, summary in entries]})
        return
    Console().print(out.environment_table(entries))
