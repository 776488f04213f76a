"""The evaluation phase over the bus: after the last training episode the agents stay, and
the world plays :class:`world.evaluation.EvaluationLoop` with them, tick by tick exactly as
training (the same ``obs``/``act`` messages, resends and drops): only the schedule differs
(every start of a set once per method, in lanes) and the agents' policy (greedy, asking the
approximator).

The world asks each agent to evaluate (an ``evaluate`` query on ``agent/<id>/control``,
answered ``evaluating`` once its final snapshot is on disk and published), lets ``prepare``
make ready what the passes need (the approximator's fits), plays the loop, hands it to
``finish`` and publishes its figures on ``world/evaluation``, on which the agents leave.  An
agent lost during the evaluation ends it at once with an error in that message: a new
process cannot take over its lanes in the middle of a pass.  The training it followed is
not affected.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from bus.control import Evaluate, Evaluating
from bus.run import EvaluationResult
from world.base import World
from world.evaluation import EvaluationLoop, EvaluationPlan
from world.server.feeds import Feeds
from world.server.roster import AgentLost, PhaseStopped, Roster
from world.server.ticks import TickDriver, WorldStats

log = logging.getLogger("wolfpack.world")


@dataclass
class Evaluation:
    """The evaluation after training: its ``plan``, one world per lane (``envs``), what to
    make ready before the passes (``prepare(plan)``) and what to do with the played loop
    (``finish(loop, seconds, error)`` returns the report whose ``methods`` go out on
    ``world/evaluation``)."""

    plan: EvaluationPlan
    envs: Sequence[World]
    prepare: Callable[[EvaluationPlan], None] | None = None
    finish: Callable[[EvaluationLoop, float, str | None], dict] | None = None

    def __post_init__(self) -> None:
        if len(self.envs) != self.plan.lanes:
            raise ValueError(f"{self.plan.lanes} lanes need as many worlds, not {len(self.envs)}")


class EvaluationPhase:
    """Plays one :class:`Evaluation` with the run's agents (see the module docstring)."""

    def __init__(
        self,
        evaluation: Evaluation,
        driver: TickDriver,
        roster: Roster,
        feeds: Feeds,
        stats: WorldStats,
        *,
        run: str,
        resend_after: float,
        agent_timeout: float,
    ) -> None:
        self.evaluation, self.driver, self.roster, self.feeds = evaluation, driver, roster, feeds
        self.stats, self.run_name = stats, run
        self.resend_after, self.agent_timeout = resend_after, agent_timeout
        self.abort: str | None = None  # set when an agent left and came back meanwhile
        self._method: str | None = None  # the pass in play

    def check_agents(self) -> None:
        """AgentLost, at once, if an agent left (or left and rejoined) during the phase."""
        if self.abort is not None:
            raise AgentLost(self.abort)
        gone = sorted(self.roster.gone())
        if gone:
            raise AgentLost(f"agents {gone} left during the evaluation")

    def run(self, first_tick: int) -> None:
        """Play the evaluation from ``first_tick`` on (main thread); publish its figures."""
        ev, plan, driver = self.evaluation, self.evaluation.plan, self.driver
        t0 = time.perf_counter()
        loop = EvaluationLoop(
            ev.envs, plan.starts, plan.methods, frames=ev.envs[0].kind != "grid",
            start_tick=first_tick,
        )  # fmt: skip
        error, played = None, False
        try:
            self.roster.generation += 1
            self._take_up(
                Evaluate(
                    generation=self.roster.generation,
                    tick=loop.tick,
                    starts=plan.starts_name,
                    n_starts=len(plan.starts),
                    lanes=plan.lanes,
                    methods=plan.methods,
                    ask=plan.ask,
                    escape=plan.escape,
                    timeout=plan.timeout,
                    policy=plan.policy,
                    epsilon=plan.epsilon,
                    seed=plan.seed,
                )
            )
            if ev.prepare is not None:
                ev.prepare(plan)
            self.check_agents()  # one may have left while the models were fitted
            log.info("evaluation: %d %s starts x %s in %d lanes", len(plan.starts),
                     plan.starts_name, list(plan.methods), plan.lanes)  # fmt: skip
            with driver.lock:
                played = True
                self._method = loop.method
                driver.begin(loop, self._advanced)
            seen = -1
            while not driver.done.wait(self.resend_after):
                self.check_agents()
                with driver.lock:
                    if driver.tick != seen:
                        seen = driver.tick
                        continue
                    driver.resend()
            if driver.fatal is not None:
                raise driver.fatal
        except PhaseStopped as exc:
            error = str(exc)
            log.warning("the evaluation stopped: %s", exc)  # the process's error says it too
        finally:
            with driver.lock:
                driver.stop()
        seconds = time.perf_counter() - t0
        report: dict = {"methods": []}
        failed: BaseException | None = None
        if ev.finish is not None:
            try:
                report = ev.finish(loop, seconds, error)
            except Exception as exc:  # a full disk: the agents must still be let go
                log.exception("the world could not record the evaluation")
                failed, error = exc, error or f"the world could not record it: {exc}"
                report = {"methods": []}
        ticks = loop.tick - first_tick if played else 0
        self.stats.evaluation = {
            "ticks": ticks,
            "seconds": round(seconds, 3),
            "error": error,
            "methods": [m for m in plan.methods if m in loop.results],
        }
        result = EvaluationResult(
            run=self.run_name,
            starts=plan.starts_name,
            n_starts=len(plan.starts),
            methods=tuple(report["methods"]),
            ticks=ticks,
            seconds=round(seconds, 3),
            error=error,
        )
        self.feeds.evaluation(result.encode())
        if failed is not None:
            raise failed
        log.info("evaluation done in %.1f s, %d ticks%s", seconds, ticks,
                 f" (error: {error})" if error else "")  # fmt: skip

    def _advanced(self, ended) -> None:
        loop = self.driver.schedule
        if not loop.finished and loop.method != self._method:
            log.info("evaluation: a pass is done at tick %d; next %s", loop.tick, loop.method)
            self._method = loop.method

    def _take_up(self, msg: Evaluate) -> None:
        """Ask every agent to evaluate until each is ready (``evaluating``)."""

        def refused(agent: int, why: str) -> None:
            raise AgentLost(f"agent {agent} refused the evaluation: {why}")

        def ready(agent: int, ack) -> None:
            log.info("agent %d evaluates a learner of %d episodes, %d states", agent,
                     ack.episodes, ack.states)  # fmt: skip

        def interrupted() -> bool:
            self.check_agents()
            return False

        self.roster.ask(msg, Evaluating, timeout=self.agent_timeout, per_query=5.0,
                        refused=refused, answered=ready, interrupted=interrupted)  # fmt: skip
