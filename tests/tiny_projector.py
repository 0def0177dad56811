"""A tiny vision projector with random weights for Gemma 3 270M, written as GGUF (issue 28):
with it llama.cpp's server takes OpenAI-style image messages for that text model, so capa's
vision client meets a real server in the tests. What it makes the model say is noise.

The layout is llama.cpp's `clip` file for a Gemma 3 projector (a SigLIP vision tower, then an
RMS-normed linear projection to the language model's width): 2 blocks of width 64, 224 px images
in 14 px patches (256 patches, 16 image tokens), projecting to 640, Gemma 3 270M's hidden size.
Weights are drawn from a seeded generator; the same seed writes the same file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WIDTH, FFN, BLOCKS, HEADS, IMAGE, PATCH, PROJECTION = 64, 128, 2, 2, 224, 14, 640


def write(path: Path, seed: int = 0) -> Path:
    import gguf

    rng = np.random.default_rng(seed)

    def weights(*shape: int, dtype=np.float16) -> np.ndarray:
        # numpy's shape is GGML's dimensions reversed: (rows, columns) is ne = [columns, rows]
        return (rng.standard_normal(shape) * 0.02).astype(dtype)

    def ones(n: int) -> np.ndarray:
        return np.ones(n, dtype=np.float32)

    def zeros(n: int) -> np.ndarray:
        return np.zeros(n, dtype=np.float32)

    writer = gguf.GGUFWriter(str(path), "clip")
    writer.add_string("general.type", "mmproj")
    writer.add_string("general.name", "capa tiny random projector")
    writer.add_uint32("general.file_type", 1)
    writer.add_bool("clip.has_vision_encoder", True)
    writer.add_uint32("clip.vision.projection_dim", PROJECTION)
    writer.add_uint32("clip.vision.image_size", IMAGE)
    writer.add_uint32("clip.vision.patch_size", PATCH)
    writer.add_uint32("clip.vision.embedding_length", WIDTH)
    writer.add_uint32("clip.vision.feed_forward_length", FFN)
    writer.add_uint32("clip.vision.block_count", BLOCKS)
    writer.add_uint32("clip.vision.attention.head_count", HEADS)
    writer.add_array("clip.vision.image_mean", [0.5, 0.5, 0.5])
    writer.add_array("clip.vision.image_std", [0.5, 0.5, 0.5])
    writer.add_string("clip.projector_type", "gemma3")
    writer.add_float32("clip.vision.attention.layer_norm_epsilon", 1e-6)
    writer.add_bool("clip.use_gelu", True)
    writer.add_uint32("general.quantization_version", 2)

    patches = (IMAGE // PATCH) ** 2
    writer.add_tensor("mm.input_projection.weight", weights(WIDTH, PROJECTION))
    writer.add_tensor("mm.soft_emb_norm.weight", ones(WIDTH))
    writer.add_tensor("v.patch_embd.bias", zeros(WIDTH))
    writer.add_tensor("v.patch_embd.weight", weights(WIDTH, 3, PATCH, PATCH, dtype=np.float32))
    writer.add_tensor("v.position_embd.weight", weights(patches, WIDTH, dtype=np.float32))
    for b in range(BLOCKS):
        for norm in ("ln1", "ln2"):
            writer.add_tensor(f"v.blk.{b}.{norm}.bias", zeros(WIDTH))
            writer.add_tensor(f"v.blk.{b}.{norm}.weight", ones(WIDTH))
        writer.add_tensor(f"v.blk.{b}.ffn_up.bias", zeros(FFN))
        writer.add_tensor(f"v.blk.{b}.ffn_up.weight", weights(FFN, WIDTH))
        writer.add_tensor(f"v.blk.{b}.ffn_down.bias", zeros(WIDTH))
        writer.add_tensor(f"v.blk.{b}.ffn_down.weight", weights(WIDTH, FFN))
        for name in ("attn_k", "attn_out", "attn_q", "attn_v"):
            writer.add_tensor(f"v.blk.{b}.{name}.bias", zeros(WIDTH))
            writer.add_tensor(f"v.blk.{b}.{name}.weight", weights(WIDTH, WIDTH))
    writer.add_tensor("v.post_ln.bias", zeros(WIDTH))
    writer.add_tensor("v.post_ln.weight", ones(WIDTH))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return path
