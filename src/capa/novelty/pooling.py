"""Evidence pooled across a batch: frames that share words the KB has never seen.

A new task shows up as many frames, and what marks its frames out is its own words, words
the KB has never seen. One frame of it says little about which hypothesis made it: a task
derived from T_i shows as few as one or two of T_i's words a frame (eating shares "cup" with
drinking), and the prior of "derived from T_i" is spread over the K tasks, so a frame alone
pays log K against "unrelated" for every frame. Frames that share at least `min_shared`
unseen words are taken to be frames of one new task, unless what they share is merely
common in the batch: new tasks done in one new place (a kitchen the KB never saw) share its
words, and a frame of one linked to frames of the other is judged on the wrong task's
evidence. A pair is kept when its shared words are specific, or make up much of the pair:

- specific: sum over the shared words w of log(n / n_w) >= log n, with n the batch's frames
  holding any unseen word and n_w those holding w: were the words independent, fewer than one
  frame of the batch would hold all of them by chance;
- or much of the pair: a Jaccard index of the two frames' unseen words of 1/3 or more (they
  share half as many as they do not), so a batch of one new task's frames, where every word is
  common, still pools.

Each frame is then judged on its own evidence plus its neighbours':

    log P(W_b, neighbours | h) = log P(W_b | h) + sum over neighbours j of log P(W_j | h)

for every hypothesis h at once, so the prior is paid once for the group and weak evidence
that points the same way in every frame adds up. A derived task's parent share lambda is one
for the group too: the sum is taken for each lambda of the grid, then lambda integrated out
(on family worlds 10-39 that lifted the median 0.908 -> 0.945 over summing each frame's
integral). Neighbours are not chained: a frame is
judged with the frames it shares words with, not with their neighbours.

The cost of the sum: a model slightly wrong for one new task is then wrong with certainty
(an unrelated task that shows a known task's room a little more than the model expects is
called derived from it); docs/novelty.md gives the measured trade. A frame with no
neighbour (a single frame, `capa detect frame.jpg`) is scored exactly as before.
"""

from __future__ import annotations

import numpy as np

from capa.novelty.core import Batch
from capa.novelty.matrix import CountsMatrix

# A frame is paired with at most this many others per unseen word (the nearest in the
# batch's order): the pairs grow linearly with the batch, not with its square, and a few
# dozen frames of one task already decide it.
WINDOW = 32
_BLOCK = 1 << 22  # neighbours' values gathered at a time: bounds the memory of the sum


def neighbours(matrix: CountsMatrix, batch: Batch, min_shared: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j): every ordered pair of frames sharing at least `min_shared` unseen words that
    are specific or much of the pair (the module's docstring). They depend on the words
    alone, not on the model's parameters: kept with the batch, so that the self-fit's grid
    (15 settings a fold) finds them once."""
    key = ("pooling-neighbours", min_shared)
    found = batch.cache.get(key)
    if found is None or found[0] is not matrix:
        found = batch.cache[key] = (matrix, _neighbours(matrix, batch, min_shared))
    return found[1]


def _neighbours(matrix: CountsMatrix, batch: Batch, min_shared: int) -> tuple[np.ndarray, np.ndarray]:
    frames: list[int] = []
    words: list[int] = []
    index: dict[str, int] = {}
    vocab = matrix.vocab
    for b, ws in enumerate(batch.words):
        for w in ws:
            if w not in vocab:
                frames.append(b)
                words.append(index.setdefault(w, len(index)))
    empty = np.zeros(0, dtype=np.int64)
    if not frames:
        return empty, empty
    frame_of = np.asarray(frames, dtype=np.int64)
    word_of = np.asarray(words, dtype=np.int64)
    order = np.lexsort((frame_of, word_of))  # by word, then frame
    frame_of, word_of = frame_of[order], word_of[order]
    holding = len(np.unique(frame_of))  # frames with any unseen word
    specificity = np.log(holding / np.bincount(word_of))  # per word: log(n / n_w)
    unseen = np.bincount(frame_of, minlength=len(batch))  # per frame
    firsts, seconds, weights = [], [], []
    for d in range(1, WINDOW + 1):
        same = word_of[d:] == word_of[:-d]
        if not same.any():
            break
        firsts.append(frame_of[:-d][same])
        seconds.append(frame_of[d:][same])
        weights.append(specificity[word_of[d:][same]])
    if not firsts:
        return empty, empty
    pair = np.concatenate(firsts) * len(batch) + np.concatenate(seconds)
    codes, inverse, shared = np.unique(pair, return_inverse=True, return_counts=True)
    i, j = codes // len(batch), codes % len(batch)
    specific = np.bincount(inverse, weights=np.concatenate(weights)) >= np.log(holding)
    much = 3 * shared >= unseen[i] + unseen[j] - shared  # Jaccard >= 1/3
    keep = (shared >= min_shared) & (specific | much)
    i, j = i[keep], j[keep]
    return np.concatenate([i, j]), np.concatenate([j, i])


def summed(values: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(B, C) per-frame log-likelihoods plus each frame's neighbours', and (B,) how many
    neighbours each frame has."""
    total = values.copy()
    i, j = pairs
    count = np.bincount(i, minlength=len(values))
    if not len(i):
        return total, count
    # Pairs sorted by frame, each frame's neighbours summed in one run (np.add.reduceat):
    # several times faster than scattering pair by pair (np.add.at), the self-fit's largest
    # cost. Columns go in blocks so that the gathered rows stay within _BLOCK values.
    order = np.argsort(i, kind="stable")
    rows, neighbour = i[order], j[order]
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    width = max(1, _BLOCK // len(rows))
    for c in range(0, values.shape[1], width):
        block = values[neighbour, c : c + width]
        total[rows[starts], c : c + width] += np.add.reduceat(block, starts, axis=0)
    return total, count
