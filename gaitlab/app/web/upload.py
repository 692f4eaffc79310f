"""Every problem of a rejected preset upload, in one message.

:func:`~gaitlab.robot.presets.preset_from_json` stops at the first problem (right for loading,
where one reason suffices). A person fixing an uploaded file wants the whole list at once, so
after a rejection the page checks the file's parts separately: the document without its
parameters, then each parameter on its own, then the parameters together (rules that join
several, such as ``phase_offsets`` only with ``gait: custom``), and lists every distinct
problem. The file is still accepted or rejected as a whole by ``preset_from_json`` alone.
"""

from __future__ import annotations

import json
from typing import Any

from gaitlab.core.params import params_from_display
from gaitlab.errors import GaitlabError
from gaitlab.robot.presets import preset_from_json

__all__ = ["upload_problems"]


def upload_problems(content: bytes, source: str, first: GaitlabError) -> list[str]:
    """The problems of ``content`` (a preset file that ``preset_from_json`` refused with
    ``first``), each as one line; ``first`` alone when the file is not a JSON object with a
    ``params`` object (nothing more can be checked separately)."""
    try:
        doc = json.loads(content)
    except (ValueError, UnicodeDecodeError):
        return [str(first)]
    if not isinstance(doc, dict) or not isinstance(doc.get("params"), dict):
        return [str(first)]
    problems: list[str] = []
    outer = _problem({**doc, "params": {}}, source)
    if outer is not None:
        problems.append(outer)
    each_ok = True
    for key, value in doc["params"].items():
        problem = _param_problem(key, value)
        if problem is not None:
            problems.append(f"params.{problem}")
            each_ok = False
    if each_ok:
        together = _problem(doc, source)
        if together is not None and together not in problems:
            problems.append(together)
    return problems or [str(first)]


def _problem(doc: dict[str, Any], source: str) -> str | None:
    try:
        preset_from_json(json.dumps(doc), source=source, name="upload")
    except GaitlabError as exc:
        return str(exc)
    return None


def _param_problem(key: str, value: Any) -> str | None:
    values = {key: value}
    if key == "phase_offsets" and value is not None:
        values["gait"] = "custom"  # the offsets on their own, without the pairing rule
    try:
        params_from_display(values)
    except GaitlabError as exc:
        return str(exc)
    return None
