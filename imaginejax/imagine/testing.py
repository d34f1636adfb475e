"""A tiny, random-weight SDXL pipeline and a tiny OWLv2 detector built from configs, fully offline (tests
and demos).

Nothing is downloaded: the two CLIP BPE tokenizers get a byte-level vocabulary written here (the 256
byte-unicode symbols, the same with the end-of-word mark, a few merges and the two special tokens),
and the text encoders, UNet and VAE are built from small configs.
`save_pretrained` writes a directory that `generate.load_pipeline` opens like real SDXL weights.
Two steps at 64x64 take well under a second on a CPU.
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path


def bytes_to_unicode() -> dict[int, str]:
    """CLIP/GPT-2 byte -> printable unicode character table (bytes that are printable map to themselves)."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    table, extra = {}, 0
    for b in range(256):
        if b in keep:
            table[b] = chr(b)
        else:
            table[b] = chr(256 + extra)
            extra += 1
    return table


def write_clip_bpe(folder: Path) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    symbols = list(bytes_to_unicode().values())
    merges = [("t", "h"), ("th", "e</w>"), ("r", "o"), ("o", "m</w>"), ("ro", "om</w>")]
    vocab_list = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges]
    vocab_list += ["<|startoftext|>", "<|endoftext|>"]
    vocab = {tok: i for i, tok in enumerate(dict.fromkeys(vocab_list))}
    vocab_path, merges_path = folder / "vocab.json", folder / "merges.txt"
    vocab_path.write_text(json.dumps(vocab), encoding="utf-8")
    merges_path.write_text("#version: 0.2\n" + "\n".join(f"{a} {b}" for a, b in merges) + "\n", encoding="utf-8")
    return vocab_path, merges_path


def build_tiny_sdxl(seed: int = 0):
    """A StableDiffusionXLPipeline with tiny random weights (in memory)."""
    # lazy, optional: diffusers / transformers (and their torch) are the `imagine` extra
    import torch
    from diffusers import AutoencoderKL, EulerDiscreteScheduler, StableDiffusionXLPipeline, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTextModelWithProjection, CLIPTokenizer

    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        sample_size=8, block_out_channels=(32, 64), layers_per_block=1,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"), up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        attention_head_dim=(2, 4), use_linear_projection=True, cross_attention_dim=64,
        addition_embed_type="text_time", addition_time_embed_dim=8, projection_class_embeddings_input_dim=80,
        norm_num_groups=32, in_channels=4, out_channels=4,
    )
    vae = AutoencoderKL(
        block_out_channels=(8, 16, 32, 32), in_channels=3, out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
        latent_channels=4, norm_num_groups=8, sample_size=64,
    )
    scheduler = EulerDiscreteScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                                       timestep_spacing="leading", steps_offset=1)
    text_cfg = dict(hidden_size=32, intermediate_size=37, num_attention_heads=4, num_hidden_layers=2,
                    vocab_size=1000, max_position_embeddings=77, projection_dim=32, bos_token_id=0, eos_token_id=2,
                    pad_token_id=1, layer_norm_eps=1e-5, hidden_act="gelu")
    text_encoder = CLIPTextModel(CLIPTextConfig(**text_cfg))
    text_encoder_2 = CLIPTextModelWithProjection(CLIPTextConfig(**text_cfg))
    with tempfile.TemporaryDirectory() as tmp:
        vocab, merges = write_clip_bpe(Path(tmp))
        # transformers 5.x trap: pass vocab/merges (not vocab_file=...) or the vocab silently has 2 tokens.
        tokenizer = CLIPTokenizer(vocab=str(vocab), merges=str(merges), model_max_length=77)
        tokenizer_2 = CLIPTokenizer(vocab=str(vocab), merges=str(merges), pad_token="!", model_max_length=77)
    if len(tokenizer) < 500:
        raise RuntimeError(f"tiny CLIP tokenizer has only {len(tokenizer)} tokens: vocabulary not loaded")
    return StableDiffusionXLPipeline(vae=vae, text_encoder=text_encoder, text_encoder_2=text_encoder_2,
                                     tokenizer=tokenizer, tokenizer_2=tokenizer_2, unet=unet, scheduler=scheduler)


def save_tiny_sdxl(folder: str | Path, seed: int = 0) -> Path:
    folder = Path(folder)
    build_tiny_sdxl(seed).save_pretrained(folder)
    return folder


def save_tiny_owlv2(folder: str | Path, seed: int = 0, *, image_size: int = 64) -> Path:
    """A random-weight Owlv2ForObjectDetection (1-layer 32-wide towers, 16x16 patches) with its
    Owlv2Processor (the byte-level CLIP BPE above, 16-token queries, images resized to ``image_size``),
    saved with ``save_pretrained`` as ``imagine fidelity --detector`` opens real OWLv2 weights. Weights are
    drawn at a tenth of the usual scale so the detection probabilities stay off 0 and 1."""
    # lazy, optional: transformers (and its torch) is the `imagine` extra
    import torch
    from transformers import CLIPTokenizer, Owlv2Config, Owlv2ForObjectDetection, Owlv2Processor
    from transformers.models.owlv2 import Owlv2ImageProcessorPil

    folder = Path(folder)
    torch.manual_seed(seed)
    with tempfile.TemporaryDirectory() as tmp:
        vocab, merges = write_clip_bpe(Path(tmp))
        # OWL-ViT / OWLv2 pad queries with "!", 16 tokens at most
        tokenizer = CLIPTokenizer(vocab=str(vocab), merges=str(merges), pad_token="!", model_max_length=16)
    if len(tokenizer) < 500:
        raise RuntimeError(f"tiny CLIP tokenizer has only {len(tokenizer)} tokens: vocabulary not loaded")
    config = Owlv2Config(
        text_config=dict(hidden_size=32, intermediate_size=37, num_attention_heads=4, num_hidden_layers=1,
                         vocab_size=len(tokenizer), max_position_embeddings=16,
                         bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                         pad_token_id=tokenizer.pad_token_id),
        vision_config=dict(hidden_size=32, intermediate_size=37, num_attention_heads=4, num_hidden_layers=1,
                           image_size=image_size, patch_size=16),
        projection_dim=32, initializer_factor=0.1)
    model = Owlv2ForObjectDetection(config).eval()
    processor = Owlv2Processor(image_processor=Owlv2ImageProcessorPil(size={"height": image_size, "width": image_size}),
                               tokenizer=tokenizer)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder
