"""`capa kb synth --world activity`: activity tasks in real English, as a vision model words them.

The pseudo-word world (`capa.synth.world.World`) keeps tasks apart by construction. Real keyword
streams do not: tasks share scene words ("person", "room", "chair"), near-duplicate pairs
differ in one or two words (stairs up / stairs down, opening / closing a can), and a
vision-language model adds its own noise. This world has all of that:

- known tasks: the 14 RHM activities, each a base vocabulary (shared within a pair) plus
  the words that tell it apart, with seeded Zipf weights, and scene words (30 % of its
  keywords): "person" and "room" in every task, 3-5 more of the room that its camera sees;
- similar tasks (eating ~ drinking, using tissue ~ cleaning, lying down ~ sitting down,
  jogging ~ walking, ...): the parent's distribution over its scene words and 30-60 % of its
  activity words, mixed (parent share 0.4-0.7) with words of their own;
- unfamiliar tasks (playing guitar, watering plants, ...): only the scene words in common;
- noise per keyword: a rare word, most likely never seen before; a synonym ("mug" for "cup"), a
  hallucinated object, plural and case variants, an adjective in front ("wooden chair"), all of
  which the normaliser sees.

Streams come in clips (4-12 frames of one task, 15 % of clips switching task half way), each
line carrying its `clip`, so per-clip detection has ground truth.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from capa.kb.normalize import normalize_phrase
from capa.synth.world import RHM_TASKS, SynthConfig, SynthTask, _pseudo_words, _zipf, check_split, stream_groups

SCENE = (
    "person",
    "man",
    "woman",
    "room",
    "chair",
    "table",
    "floor",
    "wall",
    "window",
    "door",
    "light",
    "shirt",
    "jeans",
    "indoor",
    "home",
)

# Known tasks: (pair base, words of its own). Tasks of a pair share the base and its weights.
_BASES = {
    "stairs": ("stairs", "staircase", "step", "railing", "handrail", "leg", "foot"),
    "can": ("can", "soda", "lid", "tab", "finger", "hand", "aluminium", "drink"),
    "seat": ("seat", "sofa", "cushion", "knee", "bend", "body"),
    "box": ("box", "object", "arm", "cardboard", "package", "hand"),
}
KNOWN = {
    "walking": (None, ("walk", "stride", "leg", "foot", "shoe", "forward", "hallway", "move", "pace", "corridor")),
    "stretching": (None, ("stretch", "arm", "exercise", "yoga", "extend", "limb", "mat", "flexible", "warm", "body")),
    "carrying objects": ("box", ("carry", "hold", "bag", "load", "walk")),
    "cleaning": (None, ("clean", "wipe", "cloth", "rag", "surface", "spray", "scrub", "sponge", "dust", "towel")),
    "closing cans": ("can", ("close", "press")),
    "drinking": (None, ("drink", "cup", "glass", "mouth", "sip", "water", "bottle", "lip", "beverage", "mug")),
    "lifting objects": ("box", ("lift", "raise", "heavy", "weight")),
    "opening cans": ("can", ("open", "pull")),
    "putting down": ("box", ("put", "place", "down", "set")),
    "reaching": (None, ("reach", "arm", "extend", "shelf", "hand", "grab", "high", "cupboard", "fingertip", "top")),
    "sitting down": ("seat", ("sit", "down")),
    "stairs down": ("stairs", ("down", "descend")),
    "stairs up": ("stairs", ("up", "climb")),
    "standing up": ("seat", ("stand", "up", "rise")),
}
assert tuple(sorted(KNOWN)) == tuple(sorted(RHM_TASKS))
# Similar tasks: (parent, words of its own).
SIMILAR = {
    "eating": ("drinking", ("eat", "fork", "spoon", "plate", "food", "bite", "chew", "meal", "bowl")),
    "using tissue": ("cleaning", ("tissue", "nose", "blow", "sneeze", "handkerchief", "face", "paper")),
    "lying down": ("sitting down", ("lie", "bed", "pillow", "blanket", "rest", "back", "sleep")),
    "jogging": ("walking", ("jog", "run", "sweat", "sneaker", "fast", "jogger", "outdoor")),
    "pouring": ("drinking", ("pour", "jug", "kettle", "pitcher", "liquid", "stream", "fill")),
    "sweeping": ("cleaning", ("sweep", "broom", "dustpan", "bristle", "debris", "pile")),
    "climbing ladder": ("stairs up", ("ladder", "rung", "aluminum", "tall", "grip", "rail")),
    "throwing": ("lifting objects", ("throw", "ball", "toss", "catch", "air", "fling")),
    "picking fruit": ("reaching", ("fruit", "apple", "tree", "branch", "basket", "pick")),
}
UNFAMILIAR = {
    "playing guitar": ("guitar", "string", "strum", "music", "instrument", "chord", "play", "fret"),
    "watering plants": ("watering", "plant", "pot", "leaf", "soil", "green", "flower", "garden"),
    "reading": ("book", "page", "read", "text", "novel", "library", "word", "glasses"),
    "typing": ("laptop", "keyboard", "type", "screen", "computer", "monitor", "desk", "key"),
    "brushing teeth": ("toothbrush", "tooth", "brush", "sink", "mirror", "toothpaste", "bathroom", "foam"),
    "phone call": ("phone", "talk", "ear", "call", "smartphone", "conversation", "speak", "voice"),
    "knitting": ("knit", "yarn", "needle", "wool", "stitch", "scarf", "craft", "lap"),
    "painting": ("paint", "canvas", "easel", "colour", "artist", "palette", "art", "stroke"),
}
# How a vision model words things differently now and then (raw forms; the normaliser sees them).
SYNONYMS = {
    "walk": "stroll",
    "stairs": "steps",
    "cup": "mug",
    "sofa": "couch",
    "box": "carton",
    "cloth": "rag",
    "can": "tin",
    "drink": "sip",
    "person": "individual",
    "man": "guy",
    "woman": "lady",
    "room": "space",
    "table": "desk",
    "bottle": "flask",
    "chair": "stool",
    "shirt": "top",
    "jeans": "trousers",
    "clean": "tidy",
    "lift": "hoist",
    "carry": "haul",
    "reach": "stretch",
    "soda": "cola",
    "lid": "cap",
    "eat": "dine",
    "run": "sprint",
    "bed": "mattress",
    "plate": "dish",
    "shoe": "sneaker",
}
HALLUCINATIONS = (
    "plant",
    "lamp",
    "poster",
    "tv",
    "bag",
    "phone",
    "book",
    "cup",
    "bottle",
    "clock",
    "curtain",
    "rug",
    "shelf",
    "sofa",
    "cat",
    "dog",
    "painting",
    "vase",
    "pillow",
    "box",
)
ADJECTIVES = (
    "wooden",
    "white",
    "black",
    "small",
    "large",
    "red",
    "blue",
    "metal",
    "plastic",
    "gray",
    "dark",
    "bright",
    "old",
    "young",
)


_IRREGULAR = {
    "man": "men",
    "woman": "women",
    "foot": "feet",
    "tooth": "teeth",
    "leaf": "leaves",
    "shelf": "shelves",
    "knife": "knives",
    "person": "people",
}


@lru_cache(maxsize=4096)
def variant_plural(word: str) -> str:
    """The plural a model would write, or the word itself where it has none ("jeans", "tall")."""
    form = plural(word)
    return form if normalize_phrase(form) == normalize_phrase(word) else word


def plural(word: str) -> str:
    if word in _IRREGULAR:
        return _IRREGULAR[word]
    if word.endswith(("s", "sh", "ch", "x")):
        return word + "es"
    if word.endswith("y") and word[-2:-1] not in "aeiou":
        return word[:-1] + "ies"
    return word + "s"


@dataclass(frozen=True)
class Noise:
    synonym: float = 0.07  # a word replaced by its synonym
    rare: float = 0.02  # a word replaced by a rare one, likely never seen before (open vocabulary)
    adjective: float = 0.12  # an adjective put in front ("wooden chair")
    variant: float = 0.2  # plural or capitalised form


SCENE_MASS = 0.3  # share of a task's keywords that describe the scene, not the activity


SCENE_CORE = ("person", "room")  # in every task's view: one room, one actor


def _scene(rng: np.random.Generator) -> list[str]:
    """The core scene words and 3-5 more: the part of the room a task's camera sees."""
    rest = [w for w in SCENE if w not in SCENE_CORE]
    return list(SCENE_CORE) + [str(w) for w in rng.choice(rest, int(rng.integers(3, 6)), replace=False)]


def _task(
    name: str,
    kind: str,
    scene: list[str],
    own: Sequence[str],
    own_weights: np.ndarray,
    rng: np.random.Generator,
    similar_to: str | None = None,
) -> SynthTask:
    """The task's scene words (SCENE_MASS of the weight) and its own words (the rest)."""
    scene_w = _zipf(rng, len(scene), 1.0)
    words, weights = list(scene), [SCENE_MASS * scene_w]
    for w, p in zip(own, own_weights):
        if w not in words:
            words.append(w)
            weights.append(np.array([(1 - SCENE_MASS) * p]))
    flat = np.concatenate([np.atleast_1d(x) for x in weights])
    return SynthTask(name, kind, tuple(words), flat / flat.sum(), similar_to)


class ActivityWorld:
    """The tasks of one seed; `lines` draws observations like `capa.synth.world.World`."""

    source_prefix = "synth-activity"

    def __init__(self, cfg: SynthConfig) -> None:
        self.cfg = cfg
        self.noise = Noise()
        rng = np.random.default_rng([cfg.seed, 10])
        # Rare words a model comes out with once in a while: a large pool, so most are new.
        self.rare_words = _pseudo_words(np.random.default_rng([cfg.seed, 13]), 5000, set())
        names = list(RHM_TASKS[: cfg.tasks])
        # A pair's base vocabulary (a seeded subset, seeded weights) is the same for both tasks.
        bases = {}
        for key, words in _BASES.items():
            keep = [str(w) for w in rng.choice(words, max(3, round(0.85 * len(words))), replace=False)]
            bases[key] = (keep, _zipf(rng, len(keep), cfg.zipf))
        self.known: list[SynthTask] = []
        for name in names:
            base, own = KNOWN[name]
            own_w = 0.6 * _zipf(rng, len(own), cfg.zipf)
            if base is None:
                keep = [str(w) for w in rng.choice(own, max(4, round(0.9 * len(own))), replace=False)]
                vocab, w = keep, _zipf(rng, len(keep), cfg.zipf)
            else:
                # The words that tell a pair apart come first and carry weight: a model that
                # sees someone on the stairs says "up" or "down" most of the time.
                vocab = list(own) + bases[base][0]
                w = np.concatenate([own_w, 0.4 * bases[base][1]])
            self.known.append(_task(name, "known", _scene(rng), vocab, w / w.sum(), rng))
        by_name = {t.name: t for t in self.known}
        self.novel: list[SynthTask] = []
        pool = [n for n, (parent, _) in SIMILAR.items() if parent in by_name]
        for name in [str(x) for x in rng.permutation(pool)[: cfg.similar]]:
            parent_name, own = SIMILAR[name]
            parent = by_name[parent_name]
            # T_i's distribution over the words kept (its scene and 30-60 % of its activity
            # words), mixed with the new task's own words: parent share lam in [0.4, 0.7].
            activity = [i for i, w in enumerate(parent.words) if w not in SCENE]
            share = float(rng.uniform(0.3, 0.6))
            kept = [i for i, w in enumerate(parent.words) if w in SCENE]
            kept += [int(i) for i in rng.choice(activity, max(2, round(share * len(activity))), replace=False)]
            lam = float(rng.uniform(0.4, 0.7))
            parent_w = parent.weights[kept] / parent.weights[kept].sum()
            own_w = _zipf(rng, len(own), cfg.zipf)
            words = tuple(parent.words[i] for i in kept) + tuple(own)
            weights = np.concatenate([lam * parent_w, (1 - lam) * own_w])
            self.novel.append(SynthTask(name, "similar", words, weights, parent_name))
        for name in [str(x) for x in rng.permutation(list(UNFAMILIAR))[: cfg.unfamiliar]]:
            mine = UNFAMILIAR[name]
            self.novel.append(_task(name, "unfamiliar", _scene(rng), mine, _zipf(rng, len(mine), cfg.zipf), rng))

    def _observe(self, rng: np.random.Generator, task: SynthTask) -> list[str]:
        n = min(len(task.words), int(rng.integers(self.cfg.min_words, self.cfg.max_words + 1)))
        picks = rng.choice(len(task.words), size=n, replace=False, p=task.weights)
        out = []
        for i in picks:
            word = task.words[i]
            u = rng.random(4)
            if u[0] < self.noise.rare:
                word = self.rare_words[int(rng.integers(len(self.rare_words)))]
            elif u[0] < self.noise.rare + self.cfg.noise:
                word = HALLUCINATIONS[int(rng.integers(len(HALLUCINATIONS)))]
            elif u[1] < self.noise.synonym:
                word = SYNONYMS.get(word, word)
            if u[2] < self.noise.variant:
                word = word.capitalize() if u[2] < self.noise.variant / 2 else variant_plural(word)
            if u[3] < self.noise.adjective:
                word = f"{ADJECTIVES[int(rng.integers(len(ADJECTIVES)))]} {word}"
            out.append(word)
        return out

    def lines(self, split: str, sample_seed: int = 0) -> Iterator[dict]:
        check_split(split)
        return self._lines(split, sample_seed)

    def _clips(self, rng: np.random.Generator, split: str) -> list[list[SynthTask]]:
        """Each clip as its frames' tasks: 4-12 frames, in a stream 15 % switch task half way."""
        cfg = self.cfg
        if split == "train":
            clips = []
            for task in self.known:
                start = 0
                while start < cfg.train_per_task:
                    n = int(rng.integers(4, 13))
                    clips.append([task] * min(n, cfg.train_per_task - start))
                    start += n
            return [clips[i] for i in rng.permutation(len(clips))]
        groups, mix = stream_groups(self.known, self.novel, cfg.stream_mix)

        def draw() -> SynthTask:
            g = groups[int(rng.choice(3, p=mix))]
            return g[int(rng.integers(len(g)))]

        clips, total = [], 0
        while total < cfg.stream_size:
            n = min(int(rng.integers(4, 13)), cfg.stream_size - total)
            first = draw()
            clip = [first] * n
            if n >= 4 and rng.random() < 0.15:
                second = draw()
                clip[n // 2 :] = [second] * (n - n // 2)
            clips.append(clip)
            total += n
        return clips

    def _lines(self, split: str, sample_seed: int) -> Iterator[dict]:
        rng = np.random.default_rng([self.cfg.seed, 11 if split == "train" else 12, sample_seed])
        source = f"{self.source_prefix}:{self.cfg.seed}:{split}:{sample_seed}"
        frame = 0
        for c, clip in enumerate(self._clips(rng, split)):
            for task in clip:
                yield {
                    "task": task.name,
                    "keywords": self._observe(rng, task),
                    "kind": task.kind,
                    "similar_to": task.similar_to,
                    "source": source,
                    "clip": f"{split}-{sample_seed}-{c:05d}",
                    "frame": frame,
                }
                frame += 1
