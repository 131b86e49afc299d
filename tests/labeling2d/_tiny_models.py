"""Tiny random-weight GroundingDINO, OWLv2 and SAM models (a few MB), saved as users' weight dirs.

Built on the fly, never downloaded (RECIPES.md, "Models offline").
"""

from __future__ import annotations

import json
from pathlib import Path

from cm3d_pipeline.labeling.detectors.prompts import load_prompt_table


def prompt_words() -> list[str]:
    """BERT's special tokens, "." and every word of the prompt table: a word-level vocabulary."""
    words = sorted({w for p in load_prompt_table().phrases for w in p.split()})
    return ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "."] + words


def prompt_word_tokenizer():  # -> transformers.BertTokenizerFast
    """A word-level BERT tokenizer over prompt_words() (one token per word, as bert-base-uncased gives)."""
    from transformers import BertTokenizerFast

    return BertTokenizerFast(vocab={w: i for i, w in enumerate(prompt_words())})


def char_clip_tokenizer(out: Path):  # -> (transformers.CLIPTokenizer, vocabulary size)
    """A character-level CLIP tokenizer (pad "!" = 0, start-of-text 1, end-of-text 2) with its files in `out`."""
    from transformers import CLIPTokenizer

    out.mkdir(parents=True, exist_ok=True)
    vocab = {"!": 0, "<|startoftext|>": 1, "<|endoftext|>": 2}
    for i, c in enumerate("abcdefghijklmnopqrstuvwxyz"):
        vocab[c], vocab[c + "</w>"] = 3 + i, 29 + i
    (out / "vocab.json").write_text(json.dumps(vocab))
    (out / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(vocab_file=str(out / "vocab.json"), merges_file=str(out / "merges.txt"), pad_token="!"), len(vocab)


def build_grounding_dino(out: Path) -> Path:
    """A GroundingDINO with a 1-layer Swin and a 1-layer BERT over the prompt words."""
    import torch
    from transformers import (BertConfig, GroundingDinoConfig, GroundingDinoForObjectDetection, GroundingDinoImageProcessor,
                              GroundingDinoProcessor, SwinConfig)

    torch.manual_seed(0)
    words = prompt_words()
    tokenizer = prompt_word_tokenizer()
    backbone = SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=7,
                          out_features=["stage2", "stage3", "stage4"])
    text = BertConfig(vocab_size=len(words), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                      intermediate_size=64, max_position_embeddings=256)
    config = GroundingDinoConfig(backbone_config=backbone, text_config=text, d_model=32, encoder_layers=1, decoder_layers=2,
                                 encoder_ffn_dim=64, decoder_ffn_dim=64, encoder_attention_heads=2, decoder_attention_heads=2,
                                 num_queries=30, encoder_n_points=2, decoder_n_points=2)
    GroundingDinoForObjectDetection(config).eval().save_pretrained(out)
    image_processor = GroundingDinoImageProcessor(size={"shortest_edge": 128, "longest_edge": 256})
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(out)
    return out


def build_owlv2(out: Path) -> Path:
    """An OWLv2 with 1-layer CLIP towers over a character-level CLIP tokenizer (start-of-text id 1)."""
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    torch.manual_seed(0)
    tokenizer, vocab_size = char_clip_tokenizer(out)
    config = Owlv2Config(
        text_config=dict(vocab_size=vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                         max_position_embeddings=16, bos_token_id=1, eos_token_id=2, pad_token_id=0),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=64, patch_size=16),
        projection_dim=32)
    Owlv2ForObjectDetection(config).eval().save_pretrained(out)
    Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 64, "width": 64}), tokenizer=tokenizer).save_pretrained(out)
    return out


def build_sam(out: Path) -> Path:
    """A SAM with a 2-layer ViT (hidden 32) at 256 px input."""
    import torch
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    torch.manual_seed(0)
    config = SamConfig(
        vision_config=dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, image_size=256,
                           patch_size=16, output_channels=32, window_size=4, global_attn_indexes=[1], mlp_dim=64, num_pos_feats=16),
        prompt_encoder_config=dict(hidden_size=32, image_size=256, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_dim=64, iou_head_hidden_dim=32))
    SamModel(config).eval().save_pretrained(out)
    SamProcessor(image_processor=SamImageProcessor(size={"longest_edge": 256}, pad_size={"height": 256, "width": 256})).save_pretrained(out)
    return out
