"""Every bus message, as a frozen pydantic model that validates what it holds.

A message that exists is a valid message: positions inside the map, finite numbers, a
positive-definite covariance, the stated array shapes. The codec relies on this and turns a
ValidationError into the rejection reason "invalid".
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .arrays import AnyArray, Covariance, Point, Points, Tree, Vector, same

SMALL_CAP = 64 * 1024  # agent, control, score and world messages
LARGE_CAP = 64 * 1024 * 1024  # rollouts and policy weights

AgentId = Annotated[int, Field(ge=0)]
Count = Annotated[int, Field(ge=0, le=2**63 - 1)]  # every count re-encodes as msgpack
Distance = Annotated[float, Field(ge=0.0)]
Stamp = Annotated[float, Field(ge=0.0)]  # wall-clock seconds (time.time())
EpisodeId = Annotated[str, Field(min_length=1, max_length=128)]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]+$", max_length=128)]  # also a key segment
Text = Annotated[str, Field(max_length=4096)]
Signature = Annotated[bytes, Field(max_length=128)]  # the world's Ed25519 signature (64 bytes)
PublicKey = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]  # an Ed25519 public key, hex


class Message(BaseModel):
    """Base of every message; ``max_bytes`` is the encoded size cap of its type."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    max_bytes: ClassVar[int] = SMALL_CAP

    def __eq__(self, other: object) -> bool:
        # pydantic's own __eq__ cannot compare numpy arrays.
        return type(self) is type(other) and same(self.__dict__, other.__dict__)


# --- team ------------------------------------------------------------------------------------


class Control(Message):
    """Episode start/stop from the launcher, on ``aid/<team>/control``."""

    action: Literal["start", "stop"]
    episode: EpisodeId
    seed: Count
    scenario: Tree  # the Scenario model, dumped to a plain map
    agents: Annotated[int, Field(ge=1)]
    lockstep: bool = False
    # Free-running decision order (ignored under lockstep): "sequential" waits, up to
    # order_deadline seconds, for the plans of the peers that come before an agent in
    # (distance, id) order; "async" only waits while ahead of a live peer (the old order).
    order: Literal["sequential", "async"] = "sequential"
    order_deadline: Annotated[float, Field(gt=0.0, le=600.0)] = 2.0
    planners: dict[AgentId, Annotated[str, Field(min_length=1, max_length=1024)]] = Field(
        default_factory=dict
    )  # planner spec (NAME[:CHECKPOINT_DIR]) per agent id; absent ids use the default
    # The world's public key for this episode: batches are fused only with its signature.
    world_key: PublicKey | None = None

    @model_validator(mode="after")
    def _planner_ids_exist(self) -> Control:
        extra = sorted(i for i in self.planners if i >= self.agents)
        if extra:
            raise ValueError(f"planners given for agent ids {extra} but agents={self.agents}")
        return self


class Odom(Message):
    """Position and budget of one agent; doubles as its heartbeat."""

    agent: AgentId
    position: Point
    distance: Distance
    remaining: Distance
    done: bool
    heartbeat: Count
    stamp: Stamp
    episode: EpisodeId


class MeasurementBatch(Message):
    """The measurements of one move; ``seq`` counts one agent's batches from 0. An agent
    sends its decision's intent inside (``intent``, the same agent, episode and seq): one
    message a decision, so every peer wakes and decodes once for it, not twice."""

    agent: AgentId
    seq: Count
    episode: EpisodeId
    points: Points
    values: Vector
    distance: Distance  # the agent's travelled distance when they were taken
    signature: Signature = b""  # the world's, over (episode, agent, points, values)
    intent: Intent | None = None  # the decision's, sent with its measurements

    @model_validator(mode="after")
    def _one_value_a_point(self) -> MeasurementBatch:
        if len(self.points) != len(self.values):
            raise ValueError(f"{len(self.points)} points but {len(self.values)} values")
        it = self.intent
        if it is not None and (it.agent, it.episode, it.seq) != (self.agent, self.episode,
                                                                 self.seq):
            raise ValueError("the intent inside is not of this agent, episode and seq")
        return self


class Intent(Message):
    """An agent's intent: Gaussian over its planned waypoints, stamped by distance."""

    agent: AgentId
    episode: EpisodeId
    mean: Point
    cov: Covariance
    waypoints: Points  # (m, 2), m may be 0
    distance: Distance
    stamp: Stamp  # wall time, for latency
    seq: Count


MeasurementBatch.model_rebuild()  # its `intent` field names Intent, defined after it


class Stats(Message):
    """Reply of the ``stats`` queryable: counters (decoded, rejected.<reason>, fused, ...)."""

    agent: AgentId
    counters: dict[str, Count]


class SwapRequest(Message):
    checkpoint: Annotated[str, Field(min_length=1, max_length=4096)]  # checkpoint directory


class SwapReply(Message):
    ok: bool
    version: Text  # the new weights' sha256 prefix
    reason: Text = ""


class MeasureRequest(Message):
    """Query to the world: measure the field at ``points`` for ``agent``."""

    agent: AgentId
    points: Points


class MeasureReply(Message):
    values: Vector
    signature: Signature = b""  # the world's receipt over (episode, agent, its count of
                                # the agent's points before these, points, values):
                                # belief_service.transport.signing


class Score(Message):
    """The monitor's team covariance trace against team distance."""

    distance: Distance
    trace: Annotated[float, Field(ge=0.0)]
    measurements: Count
    stamp: Stamp


# --- training --------------------------------------------------------------------------------


class Rollout(Message):
    """DPPO data from a rollout worker; ``payload`` is free-form (arrays and scalars)."""

    max_bytes: ClassVar[int] = LARGE_CAP
    worker: Name
    seq: Count
    version: Count  # the policy version the rollout was made with
    payload: Tree


class Ack(Message):
    worker: Name
    seq: Count
    accepted: bool
    reason: Text = ""


class PolicyWeights(Message):
    max_bytes: ClassVar[int] = LARGE_CAP
    version: Count
    tensors: dict[str, AnyArray]
    config: Tree = Field(default_factory=dict)


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        Control,
        Odom,
        MeasurementBatch,
        Intent,
        Stats,
        SwapRequest,
        SwapReply,
        MeasureRequest,
        MeasureReply,
        Score,
        Rollout,
        Ack,
        PolicyWeights,
    )
}

