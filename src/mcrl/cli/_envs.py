"""``mcrl envs``: the environments mcrl knows (any finite Gymnasium env works too)."""

from __future__ import annotations

from mcrl.cli import _render as out
from mcrl.cli._console import emit_json, rich_console
from mcrl.cli._options import JsonFlag


def envs(json_output: JsonFlag = False) -> None:
    """List the environments mcrl knows (any finite Gymnasium env works too)."""
    from mcrl.envs._registry import list_environments

    entries = list_environments()
    if json_output:
        emit_json({"environments": [{"id": env_id, "summary": summary} for env_id, summary in entries]})
        return
    rich_console().print(out.environment_table(entries))
