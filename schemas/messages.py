"""Message models of the swarm (DESIGN section 6): what travels on each key, validated on arrival.

    python -c "from schemas.messages import Plan; print(Plan.model_json_schema())"

Arrays are numpy float64 in Python, raw little-endian bytes on the wire (see `schemas.wire`),
nested lists in JSON. Every model forbids extra fields and non-finite numbers, and bounds every
size, so a hostile message fails validation instead of reaching the controller.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer, WithJsonSchema, model_validator

MAX_AGENTS = 64
MAX_HORIZON = 128
MAX_ITERATIONS = 1000  # p_bar
MAX_STEPS = 10_000_000
MAX_PAYLOAD_BYTES = 2 * MAX_HORIZON * 8  # `none` (float64, 2H numbers) at the largest horizon
NAME_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"

Mode = Literal["sync", "realtime"]


def _array(columns: int | None, max_rows: int, length: int | None = None):
    """Returns an Annotated float64 array type: (rows <= max_rows, columns) or a vector."""

    def check(value) -> np.ndarray:
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"not an array of numbers: {err}") from None
        if columns is None:
            if arr.ndim != 1 or (length is not None and len(arr) != length) or len(arr) > max_rows:
                raise ValueError(f"expected a vector of length {length or f'<= {max_rows}'}, got shape {arr.shape}")
        elif arr.ndim != 2 or arr.shape[1] != columns or not 1 <= arr.shape[0] <= max_rows:
            raise ValueError(f"expected shape (rows <= {max_rows}, {columns}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("array contains NaN or Inf")
        arr.flags.writeable = False
        return arr

    item = {"type": "number"}
    if columns is None:
        schema = {"type": "array", "items": item, "maxItems": length or max_rows, "minItems": length or 0}
    else:
        row = {"type": "array", "items": item, "minItems": columns, "maxItems": columns}
        schema = {"type": "array", "items": row, "minItems": 1, "maxItems": max_rows}
    schema["description"] = "float64; on the wire raw little-endian bytes (msgpack ext type 1)"
    return Annotated[np.ndarray, BeforeValidator(check), PlainSerializer(lambda a: a.tolist(), when_used="json"),
                     WithJsonSchema(schema)]


Poses = _array(3, MAX_AGENTS)  # (N, 3): x, y, theta per robot
Inputs = _array(2, MAX_AGENTS)  # (N, 2): v, omega per robot
Offsets = _array(2, MAX_AGENTS)  # (N, 2): formation shape in the goal frame
PerAgent = _array(None, MAX_AGENTS)  # (N,)
Pose = _array(None, 3, length=3)
Input2 = _array(None, 2, length=2)

AgentId = Annotated[int, Field(ge=0, lt=MAX_AGENTS)]
Step = Annotated[int, Field(ge=0, le=MAX_STEPS)]
Count = Annotated[int, Field(ge=0, le=2**63 - 1)]  # int64: the run record counts in numpy
Seconds = Annotated[float, Field(ge=0.0)]
Name = Annotated[str, Field(pattern=NAME_PATTERN)]


class Message(BaseModel):
    """Base of every wire message: strict shape, no extra fields, no NaN or Inf, immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, arbitrary_types_allowed=True)


class State(Message):
    """Simulator -> all on `state`: the measured poses at the start of time step t."""

    kind: Literal["state"] = "state"
    run_id: Name
    t: Step
    time_s: Seconds
    poses: Poses
    sent_s: float  # wall clock (time.time()) of the tick; realtime deadlines count from it


class Plan(Message):
    """Agent -> agents on `plan/<agent>`: the encoded candidate u~_i of iteration p of step t."""

    kind: Literal["plan"] = "plan"
    agent: AgentId
    t: Step
    p: Annotated[int, Field(ge=0, lt=MAX_ITERATIONS)]
    codec: Name
    payload: Annotated[bytes, Field(max_length=MAX_PAYLOAD_BYTES)]  # latent (1, L), codec.latent_dtype, LE
    republish: bool = False
    sent_s: float


class Input(Message):
    """Agent -> simulator on `input/<agent>`: the applied input u_i(t|t) and the agent's value function."""

    kind: Literal["input"] = "input"
    agent: AgentId
    t: Step
    u: Input2
    value_function: float
    sent_s: float


class AgentStats(Message):
    """Agent -> metrics on `stats/<agent>` after every step; plan counts are cumulative over the run."""

    kind: Literal["agent_stats"] = "agent_stats"
    agent: AgentId
    t: Step
    value_function: float
    expected: Count  # plans expected: N - 1 per iteration
    in_time: Count
    late: Count
    stale: Count
    invalid: Count
    sent: Count
    republished: Count
    iteration_s: Seconds  # mean over the step's iterations
    solve_s: Seconds  # propose + combine, summed over the step
    encode_s: Seconds
    decode_s: Seconds
    plan_bytes: Count  # wire size of one own plan message
    invalid_other: Count = 0  # malformed state and run messages dropped
    cpu_s: Seconds = 0.0  # process CPU of the agent since its run began (every thread: Zenoh's too)
    codec_version: Annotated[int, Field(ge=1, lt=10**9)] = 1  # version of the codec bundle this run uses
    sent_s: float


class StepRecord(Message):
    """Simulator -> metrics on `stats/simulator`: one closed-loop step, as in trajectory.csv."""

    kind: Literal["step"] = "step"
    run_id: Name
    t: Step
    time_s: Seconds
    poses: Poses  # (N, 3) at the start of the step
    inputs: Inputs  # (N, 2) applied during it
    values: PerAgent  # (N,) value function reported with each input (0 where missing)
    missing: list[AgentId] = Field(default_factory=list, max_length=MAX_AGENTS)  # no input in time
    sent_s: float


class ScenarioModel(Message):
    """A formation task (dmpc.scenarios.Scenario): initial poses, goal centre pose, formation offsets."""

    kind: Literal["scenario"] = "scenario"
    initial: Poses
    goal: Pose
    formation: Offsets

    @model_validator(mode="after")
    def _one_formation(self) -> ScenarioModel:
        if len(self.formation) != len(self.initial):
            raise ValueError(f"{len(self.initial)} initial poses but {len(self.formation)} formation offsets")
        return self


class RunControl(Message):
    """Simulator -> all on `run` (also answered as a queryable): start a run, or say that it stopped."""

    kind: Literal["run"] = "run"
    run_id: Name
    command: Literal["start", "stop"]
    mode: Mode
    scenario: ScenarioModel
    horizon: Annotated[int, Field(ge=1, le=MAX_HORIZON)]
    iterations: Annotated[int, Field(ge=1, lt=MAX_ITERATIONS)]
    steps: Annotated[int, Field(ge=1, le=MAX_STEPS)]
    codec: Name
    dt_s: Annotated[float, Field(gt=0.0)]
    started_s: float
    plant: Annotated[str, Field(pattern=r"^[a-z][a-z0-9]{0,31}$")] = "kinematic"  # the simulated robots (dmpc.plant)
    steps_done: Count = 0
    reason: Annotated[str, Field(max_length=200)] = ""
    lost: list[AgentId] = Field(default_factory=list, max_length=MAX_AGENTS)  # agents that vanished
    final_poses: Poses | None = None


MODELS: tuple[type[Message], ...] = (State, Plan, Input, AgentStats, StepRecord, ScenarioModel, RunControl)
