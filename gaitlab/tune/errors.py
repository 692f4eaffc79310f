"""The tuner's error: a bad ``gaitlab tune`` request, or a study that cannot go on."""

from __future__ import annotations

from gaitlab.errors import GaitlabError

__all__ = ["TuneError"]


class TuneError(GaitlabError):
    """A tuning request is invalid (search space, objective, output folder, executor) or an
    existing study in the output folder does not match it. The message is one line."""
