"""Seeded labelled keyword streams: a stand-in world for tests, benchmarks and first runs.

A world (fixed by `seed`) has known tasks, each a Zipf-like distribution over its own slice
of a shared vocabulary plus common scene words ("person", "room", "chair"); novel-but-similar
tasks, each a known task's distribution mixed with words no known task uses (ground truth
`similar_to`); and unfamiliar tasks, mostly new words with some scene words. Observations
draw a handful of words and, like a vision-language model, now and then hallucinate one.

Split `train` holds labelled observations of the known tasks (isolated learning); split
`stream` is a deployment stream mixing all three kinds. `sample_seed` draws another stream of
the same world, which is how calibration and evaluation get separate held-out data.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from capa.core.errors import InputError
from capa.kb.normalize import normalize_phrase

RHM_TASKS = (
    "walking",
    "stretching",
    "carrying objects",
    "cleaning",
    "closing cans",
    "drinking",
    "lifting objects",
    "opening cans",
    "putting down",
    "reaching",
    "sitting down",
    "stairs down",
    "stairs up",
    "standing up",
)
SCENE_WORDS = (
    "person",
    "room",
    "chair",
    "table",
    "floor",
    "wall",
    "window",
    "door",
    "light",
    "shirt",
)
_ONSETS = ("b", "d", "f", "g", "k", "l", "m", "n", "p", "r", "s", "t", "v", "z", "br", "kr", "tr")
_VOWELS = ("a", "e", "i", "o", "u")


WORLDS = ("pseudo", "activity", "family")


@dataclass(frozen=True)
class SynthConfig:
    world: str = "pseudo"  # pseudo-word tasks, or activity tasks in English (capa.synth.activity)
    seed: int = 0
    tasks: int = 14  # known tasks
    similar: int = 6  # novel tasks that mix a known task with new words
    unfamiliar: int = 4  # novel tasks unlike any known task
    task_vocab: int = 40  # distinct words a task uses
    zipf: float = 1.1  # word weight ~ rank^-zipf
    min_words: int = 8  # keywords per observation, drawn uniformly in [min_words, max_words]
    max_words: int = 16
    noise: float = 0.08  # chance that a keyword is a hallucination from the shared vocabulary
    new_share: tuple[float, float] = (0.2, 0.4)  # share of new words in a similar task
    train_per_task: int = 150
    stream_size: int = 600
    stream_mix: tuple[float, float, float] = (0.5, 0.3, 0.2)  # known, similar, unfamiliar
    # world family: parameters fixed inside their ranges (capa.synth.family.FAMILY_RANGES); the
    # rest are drawn from the seed, and tasks, words and noise above are the draw's, not these.
    family: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.tasks < 1 or self.similar < 0 or self.unfamiliar < 0:
            raise InputError("synth needs at least one known task and no negative counts")
        if not 1 <= self.min_words <= self.max_words:
            raise InputError("synth needs 1 <= --min-words <= --max-words")
        if not 0 <= self.noise < 1:
            raise InputError("synth --noise must be in [0, 1)")
        if self.world not in WORLDS:
            raise InputError(f"--world must be one of {', '.join(WORLDS)} (got {self.world!r})")
        if self.world == "activity" and (self.tasks > 14 or self.similar > 9 or self.unfamiliar > 8):
            raise InputError("the activity world has at most 14 known, 9 similar and 8 unfamiliar tasks")


def stream_groups(
    known: list[SynthTask], novel: list[SynthTask], mix: tuple[float, float, float]
) -> tuple[list[list[SynthTask]], np.ndarray]:
    """The known, similar and unfamiliar tasks of a stream, and the chance of each group (a
    group with no task gets none)."""
    groups = [known, [t for t in novel if t.kind == "similar"], [t for t in novel if t.kind == "unfamiliar"]]
    p = np.array([m if g else 0.0 for m, g in zip(mix, groups)])
    return groups, p / p.sum()


def check_split(split: str) -> None:
    """A wrong split name fails here, before any line is made."""
    if split not in ("train", "stream"):
        raise InputError(f"--split must be train or stream (got {split!r})")


@dataclass(frozen=True)
class SynthTask:
    name: str
    kind: str  # known | similar | unfamiliar
    words: tuple[str, ...]
    weights: np.ndarray  # sums to 1
    similar_to: str | None = None


def _pseudo_words(rng: np.random.Generator, n: int, taken: set[str]) -> list[str]:
    """Pronounceable non-words that the normaliser leaves as they are."""
    out: list[str] = []
    while len(out) < n:
        syllables = rng.integers(2, 4)
        word = "".join(str(rng.choice(_ONSETS)) + str(rng.choice(_VOWELS)) for _ in range(syllables))
        if word not in taken and normalize_phrase(word) == (word,):
            taken.add(word)
            out.append(word)
    return out


def _zipf(rng: np.random.Generator, n: int, exponent: float) -> np.ndarray:
    w = np.arange(1, n + 1, dtype=np.float64) ** -exponent
    return rng.permutation(w / w.sum())


class World:
    """The tasks of one seed, and samplers of observations from them."""

    def __init__(self, cfg: SynthConfig) -> None:
        self.cfg = cfg
        rng = np.random.default_rng([cfg.seed, 0])
        taken = set(SCENE_WORDS)
        pool_size = max(cfg.task_vocab * 2, cfg.tasks * cfg.task_vocab // 2)
        self.pool = _pseudo_words(rng, pool_size, taken)
        names = [RHM_TASKS[i] if i < len(RHM_TASKS) else f"task {i + 1:03d}" for i in range(cfg.tasks)]
        n_scene = min(len(SCENE_WORDS), max(2, cfg.task_vocab // 6))
        self.known: list[SynthTask] = []
        for name in names:
            scene = [str(w) for w in rng.choice(SCENE_WORDS, n_scene, replace=False)]
            own = [str(w) for w in rng.choice(self.pool, cfg.task_vocab - n_scene, replace=False)]
            words = tuple(scene + own)
            self.known.append(SynthTask(name, "known", words, _zipf(rng, len(words), cfg.zipf)))
        self.novel: list[SynthTask] = []
        for i in range(cfg.similar):
            base = self.known[int(rng.integers(cfg.tasks))]
            share = float(rng.uniform(*cfg.new_share))
            fresh = _pseudo_words(rng, cfg.task_vocab // 2, taken)
            words = base.words + tuple(fresh)
            weights = np.concatenate([(1 - share) * base.weights, share * _zipf(rng, len(fresh), cfg.zipf)])
            self.novel.append(SynthTask(f"{base.name} variant {i + 1}", "similar", words, weights, base.name))
        for i in range(cfg.unfamiliar):
            scene = [str(w) for w in rng.choice(SCENE_WORDS, n_scene, replace=False)]
            fresh = _pseudo_words(rng, cfg.task_vocab - n_scene, taken)
            weights = np.concatenate([0.25 * _zipf(rng, n_scene, cfg.zipf), 0.75 * _zipf(rng, len(fresh), cfg.zipf)])
            self.novel.append(SynthTask(f"unfamiliar {i + 1}", "unfamiliar", tuple(scene + fresh), weights))

    def _observe(self, rng: np.random.Generator, task: SynthTask) -> list[str]:
        n = min(len(task.words), int(rng.integers(self.cfg.min_words, self.cfg.max_words + 1)))
        # Without replacement: a model lists each keyword of a frame once.
        picks = rng.choice(len(task.words), size=n, replace=False, p=task.weights)
        words = [task.words[i] for i in picks]
        noisy = rng.random(n) < self.cfg.noise
        for j in np.flatnonzero(noisy):
            words[j] = self.pool[int(rng.integers(len(self.pool)))]
        return words

    def lines(self, split: str, sample_seed: int = 0) -> Iterator[dict]:
        """The split's lines, lazily; a wrong split name fails before any is made."""
        check_split(split)
        return self._lines(split, sample_seed)

    def _lines(self, split: str, sample_seed: int) -> Iterator[dict]:
        rng = np.random.default_rng([self.cfg.seed, 1 if split == "train" else 2, sample_seed])
        source = f"synth:{self.cfg.seed}:{split}:{sample_seed}"
        if split == "train":
            order = [t for t in self.known for _ in range(self.cfg.train_per_task)]
            order = [order[i] for i in rng.permutation(len(order))]
        else:
            groups, mix = stream_groups(self.known, self.novel, self.cfg.stream_mix)
            kinds = rng.choice(3, size=self.cfg.stream_size, p=mix)
            order = [groups[k][int(rng.integers(len(groups[k])))] for k in kinds]
        for frame, task in enumerate(order):
            yield {
                "task": task.name,
                "keywords": self._observe(rng, task),
                "kind": task.kind,
                "similar_to": task.similar_to,
                "source": source,
                "frame": frame,
            }
