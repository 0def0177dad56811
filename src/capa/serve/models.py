"""What the agent's routes answer: the response models FastAPI checks each answer against and
builds the OpenAPI schema from (a client generated from /openapi.json gets these types)."""

from __future__ import annotations

from pydantic import BaseModel, Field


class Error(BaseModel):
    """Every error: one line."""

    error: str


class Health(BaseModel):
    status: str = Field(description="ok, or error (then `error` says why)")
    kb_revision: int | None = Field(None, description="Bumped by every write to the counts")
    tasks: int | None = None
    observations: int | None = Field(None, description="Observations the serve run has taken (the whole fleet's)")
    error: str | None = None


class ClipVerdict(BaseModel):
    """The frames of one clip so far, their evidence combined."""

    id: str
    frames: int
    task: str | None
    similarity: float
    decision: str


class Step(BaseModel):
    """What one observation was taken for, and what the agent did and said."""

    seq: int = Field(description="Its number in the serve run: what feedback refers to")
    observation_id: int | None
    decision: str = Field(description="known, similar or unfamiliar")
    task: str | None = Field(description="The most similar task")
    similarity: float
    action: str = Field(description="What the task-set policy chose to do")
    chosen_set: str
    response: str = Field(description="The sentence said")
    new_task: str | None = Field(description="The task this observation made, if it made one")
    counted_task: str | None = Field(description="The task its keywords were counted into")


class Decision(Step):
    """The answer to an observation."""

    clip: ClipVerdict | None = Field(None, description="With a clip id: the clip's verdict so far")
    keywords: list[str] | None = Field(None, description="For an uploaded image: the keywords perception saw")


class Detection(Step):
    """A decision as stored, with what feedback said since."""

    label: str | None = Field(description="The task feedback said it was")
    truth: str | None = Field(description="known, similar or unfamiliar (novel, if unknown which): what it was")
    detection_correct: bool | None = Field(description="Whether the decision matched the truth")
    adaptation_correct: bool | None


class FeedbackResult(BaseModel):
    seq: int
    label: str
    truth: str | None = Field(description="known, similar or unfamiliar: what the observation really was")
    reward: float | None
    detection_correct: bool | None = Field(description="Whether the decision matched the truth")
    adaptation_correct: bool | None
    counted_task: str | None = Field(description="The task its keywords are counted in now")
    new_task: str | None = Field(description="The task it made, as feedback left it (renamed, or merged away: null)")


class TaskSummary(BaseModel):
    task: str
    origin: str = Field(
        description="isolated (built from labelled observations), transfer (made from a similar task) or explore"
    )
    parent: str | None = Field(description="For a made task: the task it was transferred from")
    keywords: int = Field(description="|V|: distinct keywords")
    total: int = Field(description="N: keyword occurrences")
    observations: int = Field(description="Labelled observations built into it")
    adapt_labelled: int
    adapt_unlabelled: int
    created: str | None = Field(description="When it was made (ISO 8601)")


class TopKeyword(BaseModel):
    keyword: str
    count: int
    p: float = Field(description="count / N")


class TaskDetail(TaskSummary):
    top_keywords: list[TopKeyword]
