"""Exports a trained VLA run as a transformers-loadable PaliGemma directory.

    python -m cast_jax.export_hf --workdir=W [--step=N] --out=DIR [--dtype=bfloat16] [--push_to_hub=USER/REPO]

DIR gets config.json, model*.safetensors, the tokenizer files (with <image> and the action tokens), the processor
files (preprocessor_config.json, processor_config.json: `AutoProcessor.from_pretrained(DIR)` builds a
PaliGemmaProcessor that preprocesses images as training did), action_tokenizer.json (the bin layout),
dataset_statistics.json (how to un-normalize each dataset's actions) and cast_jax_run.json (the run's config and
step). Loading needs only transformers; generation must pass
token_type_ids (0 for the image and prompt) so that the prefix is bidirectional, as in training.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cast_jax import cli, fs
from cast_jax.errors import InputError
from cast_jax.policies import vla as vla_policy
from cast_jax.policies.checkpoint import open_run


class ExportError(InputError, ValueError):
    """A workdir that cannot be exported (no checkpoint, not a VLA run) or a --push_to_hub that cannot run."""


def export(workdir: str, out: str, step: int | None = None, dtype: str | None = None) -> Path | str:
    """Writes the HF directory for `step` (default: latest) of the run in `workdir`; returns its path.

    A remote `out` (gs://...) is checked for write access first, then the directory is written in a local
    temporary folder (safetensors writes local files only) and copied there file by file.
    """
    import tempfile

    if fs.is_remote(out):
        fs.check_writable(out, "--out")
        with tempfile.TemporaryDirectory() as local:
            export(workdir, local, step, dtype)
            fs.copy_tree(local, out)
        return out
    from cast_jax.weights import save_hf

    run = open_run(workdir, step)
    if run.metadata.get("policy") != vla_policy.KIND:
        raise ExportError(f"{workdir}: only PaliGemma VLA runs export to Hugging Face, not {run.config['task']}")
    policy = vla_policy.VLAPolicy.from_metadata(run.metadata, run.restore_params(
        vla_policy.VLAPolicy.abstract_params(run.metadata)))
    with tempfile.TemporaryDirectory() as tmp:
        spm = Path(tmp) / "tokenizer.model"
        spm.write_bytes(policy.tokenizer.model_bytes())
        dst = save_hf(policy.params, policy.model_config, out, dtype=dtype, tokenizer=spm,
                      action_tokenizer=policy.action_tokenizer, progress=True)
    (dst / "dataset_statistics.json").write_text(json.dumps(
        {"action_normalization": run.metadata["action_normalization"],
         "metres_per_unit": run.metadata["metres_per_unit"],
         "convention": "raw = normalized * scale + center (per action dimension); metres = raw * metres_per_unit"},
        indent=2) + "\n")
    info = {"step": run.step, "tokenizer": {k: v for k, v in run.metadata["tokenizer"].items() if k != "model_b64"},
            "config": run.config}
    (dst / "cast_jax_run.json").write_text(json.dumps(info, indent=2, default=str) + "\n")
    return dst


def push_to_hub(directory: Path, repo: str) -> None:
    try:
        import huggingface_hub
    except ImportError as e:
        raise ExportError("--push_to_hub needs the huggingface_hub package (`pip install huggingface_hub`)") from e
    if huggingface_hub.get_token() is None:
        raise ExportError("--push_to_hub needs Hugging Face credentials: run `huggingface-cli login` first")
    huggingface_hub.create_repo(repo, exist_ok=True)
    huggingface_hub.upload_folder(folder_path=str(directory), repo_id=repo)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cast_jax.export_hf", description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, help="the training run's workdir")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--dtype", default=None, help="stored dtype, e.g. bfloat16 (default: as trained)")
    parser.add_argument("--push_to_hub", default="", help="also upload to this Hugging Face repo")
    args = parser.parse_args(argv)
    if args.push_to_hub and fs.is_remote(args.out):
        raise ExportError(f"--push_to_hub uploads a local folder; --out={args.out} is remote: export to a local "
                          "--out to push")
    dst = export(args.workdir, args.out, args.step, args.dtype)
    print(f"wrote {dst}")
    if args.push_to_hub:
        push_to_hub(dst, args.push_to_hub)
        print(f"pushed to https://huggingface.co/{args.push_to_hub}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
