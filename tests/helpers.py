"""Helpers that tests in several folders share: the CUDA device case, the CLI run in-process, and
two dataset folders compared file for file.

Elsewhere: fixtures in tests/conftest.py; the float64 mesh reference and the random cameras of
the kernel tests in tests/kernels/ (mesh_reference.py, scenes.py); the synthetic format-1 dataset
in tests/data/pair_dataset.py."""

import json
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from anymatch_warp.cli import cli

# The CUDA case of a device parametrisation (conftest's ``device`` has it): marked ``gpu``, so
# skipped where there is no CUDA device.
CUDA = pytest.param("cuda:0", marks=pytest.mark.gpu)

# The session's demo dataset (conftest's ``demo_dataset``): 2 scenes × 2 pairs of 64², every
# modality, SIFT verification, η = 0 so every pair is kept.
DEMO_RENDER_ARGS = ["--size", "64", "--pairs-per-image", "2", "--eta", "0", "--workers", "1", "--batch-size", "1"]


def invoke(*args, **kwargs):
    """``anymatch-warp ARGS...`` in this process (arguments turned to strings); an exception
    the command does not turn into an exit status propagates, so the test shows its traceback."""
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False, **kwargs)


def file_contents(out: Path) -> dict:
    """Every file under pairs/ and rejected/: raw bytes, except .npz members (zip headers hold
    the write time) compared member by member."""
    got = {}
    for parent in ("pairs", "rejected"):
        for f in sorted((out / parent).rglob("*")):
            if f.is_file():
                key = f.relative_to(out).as_posix()
                if f.suffix == ".npz":
                    with zipfile.ZipFile(f) as z:
                        got[key] = {n: z.read(n) for n in z.namelist()}
                else:
                    got[key] = f.read_bytes()
    return got


def layout_files(out: Path) -> dict:
    """Every file a shard layout holds besides the row files: shards, indices, staged pairs (and
    any pair folder, which a shard layout should not have), as raw bytes."""
    got = {}
    for parent in ("shards", ".staging", "pairs", "rejected"):
        for f in sorted((out / parent).rglob("*")):
            if f.is_file():
                got[f.relative_to(out).as_posix()] = f.read_bytes()
    return got


def sorted_rows(out: Path, name: str = "manifest.jsonl") -> list[str]:
    """The rows of ``out/name`` as sorted JSON strings: a manifest compared as a set of rows."""
    from anymatch_warp.data.format import read_rows

    return sorted(json.dumps(r, sort_keys=True) for r in read_rows(out / name, repair=False))


def save_tiny_sd2_inpainting(folder: Path) -> Path:
    """A Stable Diffusion inpainting pipeline of the SD2 layout (9-channel UNet, VAE, CLIP text
    encoder and tokenizer, DDIM), tiny and random (seeded), saved by diffusers (safetensors) into
    ``folder / "sd2"``; returns that folder. Needs diffusers and transformers."""
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, StableDiffusionInpaintPipeline, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    torch.manual_seed(0)
    unet = UNet2DConditionModel(
        block_out_channels=(32, 64), layers_per_block=1, sample_size=16, in_channels=9, out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"), up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=32, attention_head_dim=(2, 4), norm_num_groups=8)
    vae = AutoencoderKL(block_out_channels=[32, 64], in_channels=3, out_channels=3, latent_channels=4,
                        norm_num_groups=8, down_block_types=["DownEncoderBlock2D"] * 2,
                        up_block_types=["UpDecoderBlock2D"] * 2)
    text = CLIPTextModel(CLIPTextConfig(bos_token_id=0, eos_token_id=1, pad_token_id=1, hidden_size=32,
                                        intermediate_size=37, num_attention_heads=4, num_hidden_layers=2,
                                        vocab_size=100, max_position_embeddings=77, projection_dim=32))
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    vocab.update({c + "</w>": 2 + i for i, c in enumerate("abcdefghijklmnopqrstuvwxyz")})
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=77)
    scheduler = DDIMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False,
                              set_alpha_to_one=False, steps_offset=1)
    pipe = StableDiffusionInpaintPipeline(vae=vae, text_encoder=text, tokenizer=tokenizer, unet=unet,
                                          scheduler=scheduler, safety_checker=None, feature_extractor=None,
                                          requires_safety_checker=False)
    pipe.save_pretrained(folder / "sd2")
    return folder / "sd2"


def export_onnx(module, args: tuple, names: list[str], path: Path, dynamic: dict | None = None) -> Path:
    """``module`` exported to ONNX at ``path`` by torch's TorchScript exporter (warnings muted):
    inputs named ``names``, the output ``"out"``, ``dynamic`` as torch's ``dynamic_axes``."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=names, output_names=["out"], dynamic_axes=dynamic,
                          dynamo=False)
    return path
