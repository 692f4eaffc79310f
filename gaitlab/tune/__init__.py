"""``gaitlab tune``: search gait parameters with Optuna, episodes in PyBullet.

Layout (one concept per module): :mod:`~gaitlab.tune.space` (the tuned parameters and their
ranges), :mod:`~gaitlab.tune.objectives` (what is optimised, from the gait-quality metrics),
:mod:`~gaitlab.tune.episode` (one measured episode), :mod:`~gaitlab.tune.trial` (a trial's score
from its episodes), :mod:`~gaitlab.tune.executors` and :mod:`~gaitlab.tune.ray_backend` (where
episodes run), :mod:`~gaitlab.tune.study` (the ask/tell loop, resume, Ctrl-C),
:mod:`~gaitlab.tune.outputs` and :mod:`~gaitlab.tune.report` (the files), :mod:`~gaitlab.tune.cli`
and :mod:`~gaitlab.tune.bench`.

Importing this package imports neither Optuna, PyBullet nor Ray; they load when used.
"""

from gaitlab.tune.bench import bench_tune
from gaitlab.tune.errors import TuneError
from gaitlab.tune.objectives import OBJECTIVES, Objective, parse_objectives
from gaitlab.tune.space import DEFAULT_SPACE, SpaceDimension, TuneSpace, parse_space

__all__ = [
    "DEFAULT_SPACE",
    "OBJECTIVES",
    "Objective",
    "SpaceDimension",
    "TuneError",
    "TuneSpace",
    "bench_tune",
    "parse_objectives",
    "parse_space",
]
