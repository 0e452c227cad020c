"""Export a pre-trained encoder for others to fine-tune: OUT/encoder.safetensors (the encoder tensors under their
names; reading it runs no code), OUT/model_card.json and OUT/model_card.md (encoder config, preset, training steps
and seconds, loss weights, the shards' fingerprint and the scenes trained on, the last depth evaluation of the run
when there is one, versions, the sha256 of the weights).

  visionpad export --checkpoint runs/pt/checkpoints/last.pt --out exports/pt
  visionpad finetune --task detection --init exports/pt --shards S --labels 0.1 --out runs/det10
"""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("--checkpoint", required=True, help="a pre-training checkpoint")
    p.add_argument("--out", required=True, help="folder for encoder.safetensors and model_card.json/.md")


def run(args) -> int:
    from visionpad.train.export import export_encoder

    card = export_encoder(args.checkpoint, args.out)
    w = card["weights"]
    print(f"exported {w['tensors']} encoder tensors ({w['parameters']:,} parameters, sha256 {w['sha256'][:16]}...) "
          f"to {args.out}")
    return 0
