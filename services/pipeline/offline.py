"""Complete a recording offline: run, in dependency order, the cores whose outputs it lacks.

A recording of `fsd sim -o` holds only raw streams and truth; one of `fsd run` holds everything each service
published. Each stage runs when none of its output streams has records and one of its trigger inputs has
(after the stages before it): gateway (RAW_CAN), ins (RAW_VN300) -> estimator (IMU) -> lidar (RAW_OUSTER_LIDAR,
motion-corrected with STATE) -> slam (STATE + CONES). A core sees every record it subscribes to, the original
ones and the outputs of earlier stages, in harness order (stamp, then list order). Like the live node, a core
that raises on one message gets it counted (handler_errors) and goes on.

The result is deterministic: the original records, then each stage's outputs, stably sorted by stamp (ties
keep that order: the recording's own order, then stage order). Ties are not broken by key on purpose: that
would put e.g. fsd/raw/ouster/imu before fsd/raw/ouster/metadata and CONES before STATE at the same stamp, so
a core re-run on the completed recording would see its inputs in another order than the first time.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from schemas import keys
from schemas.keys import Stream
from services import registry
from services.common.record import Record
from services.runtime import harness
from services.runtime.carconfig import CarConfig
from services.runtime.core import Output, ServiceCore


class PipelineError(ValueError):
    """A bad request to the offline pipeline (unknown service name)."""


@dataclass(frozen=True)
class Stage:
    service: str
    # any of them present: the service ran already (GNSS_TIME, published by gateway and ins, is no evidence)
    outputs: tuple[Stream, ...]
    triggers: tuple[Stream, ...]  # none of them present: nothing to run on
    # time each handle() whose outputs include this stream (the service's update: with time alignment the input
    # that releases a scan may be a state, not the scan itself)
    timed: Stream | None = None


STAGES: tuple[Stage, ...] = (
    Stage("gateway", (keys.WHEELS, keys.STEERING, keys.BRAKES, keys.CORREVIT), (keys.RAW_CAN,)),
    Stage("ins", (keys.IMU, keys.INS, keys.GNSS_FIX, keys.HEADING, keys.ENU_REF), (keys.RAW_VN300,)),
    Stage("estimator", (keys.STATE, keys.ESTIMATOR_FILTER), (keys.IMU,)),
    Stage("lidar", (keys.CONES, keys.LIDAR_ODOMETRY, keys.LIDAR_OBSTACLES, keys.LIDAR_IMU),
          (keys.RAW_OUSTER_LIDAR,)),
    Stage("slam", (keys.SLAM_POSE, keys.SLAM_MAP), (keys.CONES,), timed=keys.SLAM_POSE),
)
SERVICES: tuple[str, ...] = tuple(s.service for s in STAGES)

Progress = Callable[[str], None]


@dataclass
class StageResult:
    service: str
    ran: bool
    reason: str = ""  # why it did not run
    inputs: int = 0
    outputs: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    handle_s: list[float] = field(default_factory=list)  # per handle() with a Stage.timed output, seconds
    handle_cpu_s: list[float] = field(default_factory=list)  # the same handles' CPU time (the live node's figure)

    def summary(self) -> dict:
        if not self.ran:
            return {"ran": False, "reason": self.reason}
        return {"ran": True, "inputs": self.inputs, "outputs": dict(sorted(self.outputs.items())),
                "counts": {k: int(v) for k, v in sorted(self.counts.items())}, "wall_s": round(self.wall_s, 3)}


@dataclass
class Completion:
    records: list[Record]
    stages: dict[str, StageResult]

    def ran(self, service: str) -> bool:
        st = self.stages.get(service)
        return st is not None and st.ran

    def summary(self) -> dict:
        return {name: st.summary() for name, st in self.stages.items()}


def _present(streams: Sequence[Stream], present_keys: set[str]) -> bool:
    return any(s.matches(k) for s in streams for k in present_keys)


def _timer(timed: Stream | None, res: StageResult) -> Callable[[Sequence[Output], float, float], None] | None:
    """The harness's on_handled: the duration and CPU time of each handle that output `timed` (the stage's
    update time)."""
    if timed is None:
        return None

    def on_handled(outputs: Sequence[Output], seconds: float, cpu_s: float) -> None:
        if any(timed.matches(k) for k, _ in outputs):
            res.handle_s.append(seconds)
            res.handle_cpu_s.append(cpu_s)

    return on_handled


def run_stage(stage: Stage, core: ServiceCore, records: list[Record], handled: dict[str, bool]) -> tuple[
        StageResult, list[Record]]:
    """One core over the records it subscribes to; `handled` caches handler_for per key (filled here)."""
    for k in {r.key for r in records}.difference(handled):
        handled[k] = core.handler_for(k) is not None
    inputs = [r for r in records if handled[r.key]]
    res = StageResult(stage.service, True, inputs=len(inputs))
    t0 = time.perf_counter()
    out = list(harness.drive(core, inputs, on_handled=_timer(stage.timed, res)))
    res.wall_s = time.perf_counter() - t0
    res.outputs = dict(Counter(r.key for r in out))
    res.counts = dict(core.counts)
    return res, out


def run_pipeline(records: Iterable[Record], config: CarConfig | None = None,
                 services: Iterable[str] | None = None, progress: Progress | None = None) -> Completion:
    """complete() with the per-service results (inputs, outputs per key, the core's counts, update times)."""
    if config is None:
        from services.runtime import carconfig

        config = carconfig.load()
    allowed = set(SERVICES if services is None else services)
    unknown = allowed.difference(SERVICES)
    if unknown:
        raise PipelineError(f"unknown service(s) {sorted(unknown)}; the pipeline knows {', '.join(SERVICES)}")
    recs = list(records)
    present = {r.key for r in recs}
    stages: dict[str, StageResult] = {}
    for stage in STAGES:
        if stage.service not in allowed:
            stages[stage.service] = StageResult(stage.service, False, "not requested")
        elif _present(stage.outputs, present):
            stages[stage.service] = StageResult(stage.service, False, "outputs in the recording")
        elif not _present(stage.triggers, present):
            stages[stage.service] = StageResult(stage.service, False, "no input")
        else:
            core, _ = registry.build(stage.service, config)  # sources are built, never started
            res, out = run_stage(stage, core, recs, {})
            stages[stage.service] = res
            recs.extend(out)
            present.update(res.outputs)
        if progress is not None:
            progress(_progress_line(stages[stage.service]))
    recs.sort(key=lambda r: r.stamp)  # stable: see the module doc
    return Completion(recs, stages)


def _progress_line(res: StageResult) -> str:
    if not res.ran:
        return f"{res.service:<10} skipped: {res.reason}"
    rejected = res.counts.get("rejected", 0)
    return (f"{res.service:<10} {res.inputs:>8} in -> {sum(res.outputs.values()):>8} out "
            f"({len(res.outputs)} keys), {rejected} rejected, {res.wall_s:6.2f} s")


def complete(records: Iterable[Record], config: CarConfig | None = None, services: Iterable[str] | None = None,
             progress: Progress | None = None) -> list[Record]:
    """The recording plus the outputs of every core it lacks, sorted by stamp (ties: see the module doc).

    config: the car config (default deploy/car.toml); services: those allowed to run (default all of SERVICES);
    progress: called with one line per stage (counts and time)."""
    return run_pipeline(records, config, services, progress).records
