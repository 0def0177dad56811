"""SQLAlchemy 2.0 tables of the knowledge base (the seed's Agent Knowledge Base, AKB).

The schema itself is owned by the Alembic migrations in `migrations/`; these classes must
match them (a test compares the two).
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

DECISIONS = ("known", "similar", "unfamiliar")


# Counts and frame numbers go up to capa.kb.records.MAX_COUNT (2**53). SQLite's INTEGER holds
# 64 bits already; PostgreSQL's would stop at 2**31 - 1, so there they are BIGINT.
Count = BigInteger().with_variant(Integer(), "sqlite")


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Meta(Base):
    """Key/value facts about the store; `revision` grows with every change to the counts."""

    __tablename__ = "kb_meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Task(Base):
    __tablename__ = "tasks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    origin: Mapped[str] = mapped_column(String(16), default="isolated")
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("tasks.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Keyword(Base):
    __tablename__ = "keywords"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    word: Mapped[str] = mapped_column(String(200), unique=True)


class TaskKeyword(Base):
    """c(w, T): how often keyword w was seen in labelled observations of task T."""

    __tablename__ = "task_keywords"
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id", ondelete="CASCADE"), primary_key=True)
    keyword_id: Mapped[int] = mapped_column(ForeignKey("keywords.id", ondelete="CASCADE"), primary_key=True)
    count: Mapped[int] = mapped_column(Count, default=0)

    __table_args__ = {"sqlite_with_rowid": False}


class Observation(Base):
    """One keyframe (or one JSONL line): what was seen, where, and by which models.

    `content_hash` identifies it across re-runs; `counted` says whether its keywords are
    already in the task counts, so a rebuild never counts anything twice.
    """

    __tablename__ = "observations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    content_hash: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(16))  # jsonl | ingest | detect
    source: Mapped[str | None] = mapped_column(Text)
    frame_index: Mapped[int | None] = mapped_column(Count)
    frame_time: Mapped[float | None] = mapped_column(Float)
    label: Mapped[str | None] = mapped_column(String(200))
    description: Mapped[str | None] = mapped_column(Text)
    backend: Mapped[str | None] = mapped_column(String(64))
    model: Mapped[str | None] = mapped_column(String(200))
    counted: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    clip_id: Mapped[int | None] = mapped_column(
        ForeignKey("clips.id", ondelete="CASCADE", name="fk_observations_clip_id"), index=True
    )

    __table_args__ = (Index("ix_observations_pending", "kind", "counted"),)


class Clip(Base):
    """One ingested file under one perception pipeline (keyframe options, models, prompts).

    `done` clips are skipped by a re-run with the same pipeline; `failed` ones are retried.
    """

    __tablename__ = "clips"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    path: Mapped[str] = mapped_column(Text)
    content_hash: Mapped[str] = mapped_column(String(64))
    pipeline: Mapped[str] = mapped_column(String(64))
    label: Mapped[str | None] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(16))  # done | failed
    error: Mapped[str | None] = mapped_column(Text)
    frames: Mapped[int] = mapped_column(Integer, default=0)
    vision: Mapped[str] = mapped_column(String(200))  # backend:model
    text: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    __table_args__ = (UniqueConstraint("content_hash", "pipeline", name="uq_clips_content_pipeline"),)


class ObservationKeyword(Base):
    __tablename__ = "observation_keywords"
    observation_id: Mapped[int] = mapped_column(ForeignKey("observations.id", ondelete="CASCADE"), primary_key=True)
    keyword_id: Mapped[int] = mapped_column(ForeignKey("keywords.id", ondelete="CASCADE"), primary_key=True)
    count: Mapped[int] = mapped_column(Count, default=1)

    __table_args__ = {"sqlite_with_rowid": False}


class Detection(Base):
    __tablename__ = "detections"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    observation_id: Mapped[int] = mapped_column(ForeignKey("observations.id", ondelete="CASCADE"), index=True)
    task_id: Mapped[int | None] = mapped_column(ForeignKey("tasks.id", ondelete="SET NULL"))
    similarity: Mapped[float] = mapped_column(Float)
    decision: Mapped[str] = mapped_column(String(16))
    method: Mapped[str] = mapped_column(String(32))
    params: Mapped[dict] = mapped_column(JSON)  # thresholds, alpha, jaccard, ...
    kb_revision: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Calibration(Base):
    """Thresholds fitted on a labelled held-out stream by `capa kb calibrate`."""

    __tablename__ = "calibrations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    method: Mapped[str] = mapped_column(String(32), index=True)
    known_threshold: Mapped[float] = mapped_column(Float)
    similar_threshold: Mapped[float] = mapped_column(Float)
    params: Mapped[dict] = mapped_column(JSON)
    metrics: Mapped[dict] = mapped_column(JSON)
    kb_revision: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ABARun(Base):
    """One `capa abatest` run of one learner under one condition, all its trials."""

    __tablename__ = "aba_runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    learner: Mapped[str] = mapped_column(String(32))
    condition: Mapped[str] = mapped_column(String(16))
    trials: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict] = mapped_column(JSON)
    learner_config: Mapped[dict] = mapped_column(JSON)
    versions: Mapped[dict] = mapped_column(JSON)  # capa, numpy, torch, gymnasium, python
    seconds: Mapped[float] = mapped_column(Float)
    steps: Mapped[int] = mapped_column(BigInteger)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    reports_events: Mapped[bool] = mapped_column(Boolean, default=False)  # no events may mean none seen
    # running (updated_at is its heartbeat) | interrupted (Ctrl-C, SIGTERM) | done
    status: Mapped[str] = mapped_column(String(16), default="done", server_default="done")
    updated_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    owner: Mapped[str | None] = mapped_column(String(32))  # the process running it (migration 0011)
    heartbeat_seconds: Mapped[float | None] = mapped_column(Float)  # how often its heartbeat beats


class ABAChunk(Base):
    """Trials [first_trial, first_trial + trials) of a run, computed by a worker and stored whole."""

    __tablename__ = "aba_chunks"
    run_id: Mapped[int] = mapped_column(ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True)
    first_trial: Mapped[int] = mapped_column(Integer, primary_key=True)
    trials: Mapped[int] = mapped_column(Integer)
    seconds: Mapped[float] = mapped_column(Float)
    steps: Mapped[int] = mapped_column(BigInteger)
    worker: Mapped[str] = mapped_column(Text)
    stored_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Preset(Base):
    """Named settings of one learner (`abatest --preset NAME`), from `capa tune` or saved by hand."""

    __tablename__ = "presets"
    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    learner: Mapped[str] = mapped_column(String(32), primary_key=True)  # an ABA learner, or "taskset"
    settings: Mapped[dict] = mapped_column(JSON)
    source: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ABACheckpoint(Base):
    """The latest state of an unfinished run, from which `capa abatest resume` continues."""

    __tablename__ = "aba_checkpoints"
    run_id: Mapped[int] = mapped_column(ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True)
    epochs: Mapped[int] = mapped_column(BigInteger)  # epochs finished, all trials together
    state: Mapped[bytes] = mapped_column(LargeBinary)  # harness, env and learner as data (capa.rl.aba.checkpoint)
    saved_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class ABAPhase(Base):
    __tablename__ = "aba_phases"
    run_id: Mapped[int] = mapped_column(ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True)
    trial: Mapped[int] = mapped_column(Integer, primary_key=True)
    phase: Mapped[str] = mapped_column(String(4), primary_key=True)  # A1 | B | A2
    epochs: Mapped[int] = mapped_column(Integer)
    epochs_to_success: Mapped[int | None] = mapped_column(Integer)  # None: not reached
    start_step: Mapped[int | None] = mapped_column(BigInteger)  # steps before the phase began; None: never

    __table_args__ = {"sqlite_with_rowid": False}


class ABAEpoch(Base):
    __tablename__ = "aba_epochs"
    run_id: Mapped[int] = mapped_column(ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True)
    trial: Mapped[int] = mapped_column(Integer, primary_key=True)
    phase: Mapped[str] = mapped_column(String(4), primary_key=True)
    epoch: Mapped[int] = mapped_column(Integer, primary_key=True)
    steps: Mapped[int] = mapped_column(Integer)
    return_: Mapped[float] = mapped_column("return", Float)

    __table_args__ = {"sqlite_with_rowid": False}


class ABAEvent(Base):
    """Something a learner reported during a trial (the `capa` learner: alarm, reload, remap...)."""

    __tablename__ = "aba_events"
    run_id: Mapped[int] = mapped_column(ForeignKey("aba_runs.id", ondelete="CASCADE"), primary_key=True)
    trial: Mapped[int] = mapped_column(Integer, primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    step: Mapped[int] = mapped_column(BigInteger)  # the trial's step, counted from the run's start
    kind: Mapped[str] = mapped_column(String(16))
    detail: Mapped[dict] = mapped_column(JSON)

    __table_args__ = {"sqlite_with_rowid": False}


class ResponseSet(Base):
    """What the robot may say for one task (or, named "explore", for what it does not know)."""

    __tablename__ = "response_sets"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    task_id: Mapped[int | None] = mapped_column(ForeignKey("tasks.id", ondelete="SET NULL"), unique=True)
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("response_sets.id", ondelete="SET NULL"))
    origin: Mapped[str] = mapped_column(String(16))  # package | import | template | transfer
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Response(Base):
    __tablename__ = "responses"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    set_id: Mapped[int] = mapped_column(ForeignKey("response_sets.id", ondelete="CASCADE"))
    text: Mapped[str] = mapped_column(Text)

    __table_args__ = (UniqueConstraint("set_id", "text", name="uq_responses_set_text"),)


class Policy(Base):
    """A trained task-set policy: its weights, which task each action stands for, its curve."""

    __tablename__ = "policies"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))
    kb_revision: Mapped[int] = mapped_column(Integer)
    slots: Mapped[list] = mapped_column(JSON)
    config: Mapped[dict] = mapped_column(JSON)
    curve: Mapped[list] = mapped_column(JSON)
    state: Mapped[bytes] = mapped_column(LargeBinary)
    updates: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class AdaptRun(Base):
    """One `capa adapt` over a stream: where it is, so a killed run resumes there."""

    __tablename__ = "adapt_runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    source: Mapped[str] = mapped_column(Text)
    source_hash: Mapped[str] = mapped_column(String(64), index=True)
    position: Mapped[int] = mapped_column(Integer, default=0)
    total: Mapped[int | None] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))
    config: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class AdaptStep(Base):
    """One observation of an adapt run: what was detected, done, said, and what feedback said."""

    __tablename__ = "adapt_steps"
    run_id: Mapped[int] = mapped_column(ForeignKey("adapt_runs.id", ondelete="CASCADE"), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    observation_id: Mapped[int | None] = mapped_column(ForeignKey("observations.id", ondelete="SET NULL"))
    label: Mapped[str | None] = mapped_column(String(200))
    kind: Mapped[str | None] = mapped_column(String(16))
    truth: Mapped[str | None] = mapped_column(String(16))
    truth_similar_to: Mapped[str | None] = mapped_column(String(200))
    decision: Mapped[str] = mapped_column(String(16))
    similarity: Mapped[float] = mapped_column(Float)
    nearest_task: Mapped[str | None] = mapped_column(String(200))
    action: Mapped[str] = mapped_column(String(16))
    chosen_set: Mapped[str] = mapped_column(String(200))
    response: Mapped[str] = mapped_column(Text)
    counted_task: Mapped[str | None] = mapped_column(String(200))
    counted_task_id: Mapped[int | None] = mapped_column(Integer)  # the same task by id (migration 0010)
    new_task: Mapped[str | None] = mapped_column(String(200))
    reward: Mapped[float | None] = mapped_column(Float)
    detection_correct: Mapped[bool | None] = mapped_column(Boolean)
    adaptation_correct: Mapped[bool | None] = mapped_column(Boolean)

    __table_args__ = {"sqlite_with_rowid": False}


class AdaptCandidate(Base):
    """An observation kept open until enough like it arrive to make a task: an unfamiliar one
    (no parent), or a similar one, derived from its nearest known task (`parent_id`)."""

    __tablename__ = "adapt_candidates"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("adapt_runs.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(Integer)
    keywords: Mapped[dict] = mapped_column(JSON)
    label: Mapped[str | None] = mapped_column(String(200))
    task_id: Mapped[int | None] = mapped_column(ForeignKey("tasks.id", ondelete="SET NULL"))
    parent_id: Mapped[int | None] = mapped_column(Integer)  # a task id; not a foreign key (migration 0008)
