"""Every message of the wire contract, by family (the codec is :mod:`bus.codec`).

=====================  =========================================================
:mod:`bus.ticks`       ``obs``, ``act``: the lockstep, every lane of a tick
:mod:`bus.control`     ``rollback``/``rolled-back``, ``evaluate``/``evaluating``
:mod:`bus.run`         ``info``, ``scene``, ``state``, ``states``, ``episode``,
                       ``history``, ``snapshot``, ``evaluation``
:mod:`bus.approximation`  ``fit``/``fitted``, ``act_query``/``act_result``,
                       ``answer``, ``error``
=====================  =========================================================

Versions: ``obs`` and ``act`` are 3 (lanes; 1 and 2 and the evaluation's ``eval_obs`` and
``eval_act`` are retired and refused saying so), ``state`` is 2 (world-agnostic since the
arena), ``evaluate`` is 2 (the evaluation policy and its seed), every other kind is 1.
"""

from __future__ import annotations

from bus.approximation import ActRequest, ActResult, Answer, ErrorReply, FitRequest, FitResult
from bus.codec import Message
from bus.control import Evaluate, Evaluating, Rollback, RolledBack
from bus.run import (
    EpisodeEnd,
    EvaluationResult,
    History,
    Scene,
    SnapshotMsg,
    StateBatch,
    WorldInfo,
    WorldState,
)
from bus.ticks import Act, Obs

ALL_MESSAGES: tuple[type[Message], ...] = (
    Obs,
    Act,
    Rollback,
    RolledBack,
    Evaluate,
    Evaluating,
    WorldInfo,
    Scene,
    WorldState,
    StateBatch,
    EpisodeEnd,
    History,
    SnapshotMsg,
    EvaluationResult,
    FitRequest,
    FitResult,
    ActRequest,
    ActResult,
    Answer,
    ErrorReply,
)
