"""`capa kb synth --world family`: a randomized family of keyword worlds, one per seed.

The activity world is one band of statistics; a detector tuned on it can miss on a
vocabulary it never met. A family member draws its statistics from wide ranges instead
(`FAMILY_RANGES`; `--set NAME=VALUE` fixes one inside its range):

- known tasks (5-50), each with 8-150 words of its own drawn from a vocabulary of 100-10 000
  words, Zipf-weighted, overlapping at random where the vocabulary is small; near-duplicate
  pairs that share a base and differ in 1-3 words (as stairs up / stairs down);
- scene words that every task shares, 10-40 % of a task's keywords;
- similar tasks: a known parent's distribution over a subset of its words (from one word,
  as eating shares "cup" with drinking, to all of them) at parent share 0.1-0.7 of the
  keywords (at least 1.5 parent words in a frame on average, so the parent shows in most
  frames), the rest scene words and words of their own (mostly new, some known elsewhere);
- unfamiliar tasks: 40-85 % words nobody has seen, the rest scene words (a known task's
  activity word reaches them only as the model's noise);
- a new place: up to 30 % of every new task's own words come from one set of words nobody
  has seen (tasks done in a room the KB never saw), so new tasks share unseen words;
- vision-model noise at rates of the world's own: synonyms, hallucinated objects, plural
  forms, rare words never seen again.

Words are pronounceable non-words (the normaliser leaves them as they are), so nothing in
English gives the detector a hint; streams come in clips as in the activity world.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from capa.core.errors import InputError
from capa.synth.activity import ActivityWorld
from capa.synth.world import SynthConfig, SynthTask, _pseudo_words, _zipf

# name: (lowest, highest); integers where both ends are ints.
FAMILY_RANGES: dict[str, tuple[float, float]] = {
    "tasks": (5, 50),  # known tasks
    "vocab": (100, 10_000),  # words the known tasks' own words are drawn from
    "task_words": (8, 150),  # words of its own a known task uses (overlapping where vocab is small)
    "min_words": (4, 20),  # keywords per observation: lowest ...
    "max_words": (4, 20),  # ... and highest
    "scene_share": (0.1, 0.4),  # share of a task's keywords that are scene words every task shares
    "parent_share_min": (0.1, 0.7),  # a similar task's parent share, drawn per task between these
    "parent_share_max": (0.1, 0.7),
    "unseen_min": (0.4, 0.85),  # an unfamiliar task's share of unseen words, drawn per task
    "unseen_max": (0.4, 0.85),
    "pairs": (0.0, 0.5),  # share of known tasks in near-duplicate pairs
    "similar": (2, 10),  # similar tasks
    "unfamiliar": (2, 8),  # unfamiliar tasks
    "synonym": (0.0, 0.1),  # per keyword: replaced by its synonym
    "hallucination": (0.0, 0.12),  # ... by an object the model imagines
    "plural": (0.0, 0.25),  # ... by its plural form
    "rare": (0.0, 0.04),  # ... by a rare word, most likely never seen again
    "zipf": (0.6, 1.4),  # word weight ~ rank^-zipf
    "train_per_task": (20, 200),  # labelled observations per known task
    # share of a new task's own words that are a new place's, the same for every new task
    # (tasks done in a kitchen the KB never saw); drawn last, so the others' draws stay as they were
    "new_place": (0.0, 0.3),
}
_LOG_SCALE = ("tasks", "vocab", "task_words")  # drawn uniformly in log: as many small worlds as large ones
_INTEGER = ("tasks", "vocab", "task_words", "min_words", "max_words", "similar", "unfamiliar", "train_per_task")


def parse_family(values: Mapping[str, str]) -> tuple[tuple[str, float], ...]:
    """`--set NAME=VALUE` pairs checked against their ranges; one error for the first bad one."""
    fixed = []
    for name, text in values.items():
        if name not in FAMILY_RANGES:
            raise InputError(f"--set {name}: not a family parameter (they are: {', '.join(FAMILY_RANGES)})")
        low, high = FAMILY_RANGES[name]
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"--set {name}={text}: not a number") from None
        if not low <= value <= high or (name in _INTEGER and value != int(value)):
            kind = "a whole number" if name in _INTEGER else "a number"
            raise InputError(f"--set {name}={text}: must be {kind} in [{low:g}, {high:g}]")
        fixed.append((name, value))
    return tuple(sorted(fixed))


def draw_spec(seed: int, fixed: tuple[tuple[str, float], ...] = ()) -> dict[str, float]:
    """A member's statistics: each parameter uniform in its range (tasks and vocabulary in
    log), unless fixed; paired ends (min/max) are put in order."""
    rng = np.random.default_rng([seed, 20])
    spec: dict[str, float] = {}
    for name, (low, high) in FAMILY_RANGES.items():
        u = rng.random()  # drawn for every name, so fixing one leaves the others' draws alone
        if name in _LOG_SCALE:
            value = float(np.exp(np.log(low) + u * (np.log(high) - np.log(low))))
        else:
            value = low + u * (high - low)
        spec[name] = float(round(value)) if name in _INTEGER else value
    spec.update(dict(fixed))
    given = dict(fixed)
    for lo, hi in (("min_words", "max_words"), ("parent_share_min", "parent_share_max"), ("unseen_min", "unseen_max")):
        if spec[lo] > spec[hi] and lo not in given and hi not in given:
            spec[lo], spec[hi] = spec[hi], spec[lo]
        elif spec[lo] > spec[hi] and lo in given and hi not in given:
            spec[hi] = spec[lo]  # one end fixed: the drawn other end follows it
        elif spec[lo] > spec[hi] and hi in given and lo not in given:
            spec[lo] = spec[hi]
        if spec[lo] > spec[hi]:
            raise InputError(f"--set: {lo} ({spec[lo]:g}) must not exceed {hi} ({spec[hi]:g})")
    return spec


@dataclass(frozen=True)
class Noise:
    synonym: float
    hallucination: float
    plural: float
    rare: float


class FamilyWorld(ActivityWorld):
    """One member of the family: its tasks, drawn from the seed's statistics."""

    source_prefix = "synth-family"

    def __init__(self, cfg: SynthConfig) -> None:
        spec = draw_spec(cfg.seed, cfg.family)
        self.spec = spec
        k = int(spec["tasks"])
        self.cfg = SynthConfig(
            world="family",
            seed=cfg.seed,
            tasks=k,
            similar=int(spec["similar"]),
            unfamiliar=int(spec["unfamiliar"]),
            min_words=int(spec["min_words"]),
            max_words=int(spec["max_words"]),
            zipf=spec["zipf"],
            train_per_task=int(spec["train_per_task"]),
            stream_size=cfg.stream_size,
            stream_mix=cfg.stream_mix,
            family=cfg.family,
        )
        rng = np.random.default_rng([cfg.seed, 21])
        taken: set[str] = set()
        zipf = spec["zipf"]
        vocab = _pseudo_words(rng, int(spec["vocab"]), taken)
        scene = _pseudo_words(rng, int(rng.integers(4, 17)), taken)
        self.noise_rates = Noise(spec["synonym"], spec["hallucination"], spec["plural"], spec["rare"])
        # Objects a model imagines in any room: a few words of the vocabulary, seen in training.
        self.hallucinations = [str(w) for w in rng.choice(vocab, min(20, len(vocab)), replace=False)]
        self.rare_words = _pseudo_words(np.random.default_rng([cfg.seed, 22]), 3000, set(taken))
        taken |= set(self.rare_words)
        self.synonyms = dict(
            zip(rng.permutation(vocab)[: len(vocab) // 3].tolist(), _pseudo_words(rng, len(vocab) // 3, taken))
        )
        sigma = spec["scene_share"]
        n_own = min(int(spec["task_words"]), len(vocab))

        def scene_of() -> tuple[list[str], np.ndarray]:
            extra = int(rng.integers(1, len(scene) - 1))
            words = scene[:2] + [str(w) for w in rng.choice(scene[2:], extra, replace=False)]
            return words, _zipf(rng, len(words), 1.0)

        def make(
            name: str, kind: str, parts: list[tuple[list[str], np.ndarray, float]], parent: str | None = None
        ) -> SynthTask:
            """A task from (words, weights, share) parts; a word in two parts keeps both weights."""
            weight: dict[str, float] = {}
            for words, w, share in parts:
                if share <= 0:  # a part a world does without (no new place): no word of it is drawn
                    continue
                for word, p in zip(words, w):
                    weight[word] = weight.get(word, 0.0) + share * float(p)
            total = sum(weight.values())
            return SynthTask(name, kind, tuple(weight), np.array(list(weight.values())) / total, parent)

        # Known tasks; the first 2 x pairs of them are near-duplicate pairs sharing a base.
        n_pairs = int(round(spec["pairs"] * k / 2))
        self.known = []
        own_words: dict[str, tuple[list[str], np.ndarray]] = {}
        base_words: list[str] = []
        base_w = np.zeros(0)
        for i in range(k):
            name = f"task {i + 1:02d}"
            if not (i < 2 * n_pairs and i % 2 == 1):  # the second of a pair keeps the first's base
                base_words = [str(w) for w in rng.choice(vocab, n_own, replace=False)]
                base_w = _zipf(rng, n_own, zipf)
            if i < 2 * n_pairs:
                # 1-3 words that tell the pair apart, carrying 15-50 % of the activity words' weight.
                tell = _pseudo_words(rng, int(rng.integers(1, 4)), taken)
                d = float(rng.uniform(0.15, 0.5))
                words = tell + base_words
                w = np.concatenate([d * _zipf(rng, len(tell), zipf), (1 - d) * base_w])
            else:
                words, w = base_words, base_w
            own_words[name] = (words, w)
            s_words, s_w = scene_of()
            self.known.append(make(name, "known", [(s_words, s_w, sigma), (words, w, 1 - sigma)]))

        self.novel = []
        # Its own generator: the words and weights drawn above and below stay as they were.
        place_rng = np.random.default_rng([cfg.seed, 23])
        place = _pseudo_words(place_rng, int(place_rng.integers(4, 11)), taken)
        place_w = _zipf(place_rng, len(place), 1.0)
        at_place = spec["new_place"]
        known_vocab = sorted({w for t in self.known for w in t.words} - set(scene))
        users: dict[str, int] = {}
        for task_words, _ in own_words.values():
            for word in task_words:
                users[word] = users.get(word, 0) + 1
        for j in range(int(spec["similar"])):
            parent = self.known[int(rng.integers(k))]
            p_words, p_w = own_words[parent.name]
            # From one shared word to all of the parent's: log-uniform in the count.
            keep = int(round(np.exp(rng.uniform(0, np.log(len(p_words))))))
            # What it shares is what marks the parent out (as "cup" marks drinking): words
            # drawn by their weight over the number of known tasks that use them.
            mark = p_w / np.array([users[w] for w in p_words])
            kept = rng.choice(len(p_words), keep, replace=False, p=mark / mark.sum())
            # The parent shows in most frames: at least 1.5 of its words expected in a frame.
            mean_words = (spec["min_words"] + spec["max_words"]) / 2
            low = max(spec["parent_share_min"], min(1.5 / mean_words, spec["parent_share_max"]))
            lam = float(rng.uniform(low, spec["parent_share_max"]))
            fresh = _pseudo_words(rng, int(rng.integers(6, 41)), taken)
            borrowed = [str(w) for w in rng.choice(known_vocab, int(rng.integers(0, 6)), replace=False)]
            b_share = float(rng.uniform(0, 0.15)) if borrowed else 0.0
            s_words, s_w = scene_of()
            rest = 1 - lam
            self.novel.append(
                make(
                    f"similar {j + 1:02d}",
                    "similar",
                    [
                        ([p_words[i] for i in kept], p_w[kept] / p_w[kept].sum(), lam),
                        (s_words, s_w, rest * sigma),
                        (fresh, _zipf(rng, len(fresh), zipf), rest * (1 - sigma) * (1 - b_share) * (1 - at_place)),
                        (borrowed, _zipf(rng, len(borrowed), zipf), rest * (1 - sigma) * b_share),
                        (place, place_w, rest * (1 - sigma) * (1 - b_share) * at_place),
                    ],
                    parent.name,
                )
            )
        for j in range(int(spec["unfamiliar"])):
            # Unseen words and the room's scene words: nothing of a known task's activity.
            unseen = float(rng.uniform(spec["unseen_min"], spec["unseen_max"]))
            fresh = _pseudo_words(rng, int(rng.integers(8, 41)), taken)
            s_words, s_w = scene_of()
            self.novel.append(
                make(
                    f"unfamiliar {j + 1:02d}",
                    "unfamiliar",
                    [
                        (s_words, s_w, 1 - unseen),
                        (fresh, _zipf(rng, len(fresh), zipf), unseen * (1 - at_place)),
                        (place, place_w, unseen * at_place),
                    ],
                )
            )

    def _observe(self, rng: np.random.Generator, task: SynthTask) -> list[str]:
        n = min(len(task.words), int(rng.integers(self.cfg.min_words, self.cfg.max_words + 1)))
        picks = rng.choice(len(task.words), size=n, replace=False, p=task.weights)
        noise = self.noise_rates
        out = []
        for i in picks:
            word = task.words[i]
            u = rng.random(3)
            if u[0] < noise.rare:
                word = self.rare_words[int(rng.integers(len(self.rare_words)))]
            elif u[0] < noise.rare + noise.hallucination:
                word = self.hallucinations[int(rng.integers(len(self.hallucinations)))]
            elif u[1] < noise.synonym:
                word = self.synonyms.get(word, word)
            if u[2] < noise.plural:
                word += "s"  # a form the normaliser cannot fold for a word it does not know
            out.append(word)
        return out
