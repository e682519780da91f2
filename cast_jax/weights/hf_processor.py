"""Hugging Face processor files for an exported PaliGemma: what `AutoProcessor.from_pretrained(dir)` needs beside
the tokenizer files (`hf_tokenizer`) to build transformers' PaliGemmaProcessor.

The image processor repeats cast_jax's preprocessing: a resize to the model's square resolution with bilinear
interpolation (`cast_jax.data.frames.decode_resize`), then x / 255 normalized with mean 0.5 and std 0.5, which is
`cast_jax.models.paligemma.image_to_model_range`'s x / 127.5 - 1. A frame already at the model's resolution gives
the same pixel values (up to float rounding); other sizes are resized by PIL, whose bilinear filter differs from
TensorFlow's in the last grey levels.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cast_jax.models.paligemma import PaliGemmaConfig

PIL_BILINEAR = 2  # PIL.Image.Resampling.BILINEAR, the value transformers stores as `resample`
PROCESSOR_CLASS = "PaliGemmaProcessor"


def processor_configs(config: PaliGemmaConfig) -> dict[str, dict[str, Any]]:
    """File name -> content of the processor files for `config`'s image size and number of image tokens."""
    size = config.vision.image_size
    image_processor = {
        "image_processor_type": "SiglipImageProcessor", "processor_class": PROCESSOR_CLASS,
        "image_seq_length": config.vision.num_patches, "do_convert_rgb": True,
        "do_resize": True, "size": {"height": size, "width": size}, "resample": PIL_BILINEAR,
        "do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True,
        "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
    }
    return {"preprocessor_config.json": image_processor, "processor_config.json": {"processor_class": PROCESSOR_CLASS}}


def write_processor(config: PaliGemmaConfig, dst: str | Path) -> list[Path]:
    """Writes the processor files into `dst`; returns their paths."""
    written = []
    for name, content in processor_configs(config).items():
        path = Path(dst) / name
        path.write_text(json.dumps(content, indent=2) + "\n")
        written.append(path)
    return written
