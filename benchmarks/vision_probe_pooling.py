"""Where does the target's position get lost: in the encoder, or in the pooling?

Ridge probes (``rpt_torchrl.vision.probe.linear_probe``, split by episode) from one encoder's
tokens pooled several ways (whatever pooling the file stores), and from raw downsampled pixels, to the task target's xy
(``("privileged", "object_pos")`` of the red cube). If raw pixels beat the latents, the encoder
(not the pooling) discards the position.

    python benchmarks/vision_probe_pooling.py --encoder runs/small/vision/encoder.pt --data runs/small/data/pick
"""

from __future__ import annotations

import argparse
import pathlib

import torch
from tensordict import TensorDict

from rpt_torchrl.data import read_meta
from rpt_torchrl.keys import EPISODE_KEY, image_key
from rpt_torchrl.vision import load_encoder
from rpt_torchrl.vision.mae import _resize, normalize_frames
from rpt_torchrl.vision.probe import linear_probe, privileged_target
from rpt_torchrl.vision.vit import spatial_soft_argmax


@torch.no_grad()
def pooled_features(encoder, frames: torch.Tensor, *, mean, std, batch_size: int = 256) -> dict[str, torch.Tensor]:
    """``{pooling: [N, F]}`` of uint8 frames ``[N, H, W, 3]``: mean, CLS, 2×2 grid of means, keypoints, raw pixels."""
    tokens = torch.cat([encoder.forward_tokens(_resize(normalize_frames(frames[s : s + batch_size], mean=mean, std=std),
                                                       encoder.image_size))
                        for s in range(0, frames.shape[0], batch_size)])
    side = int((tokens.shape[1] - 1) ** 0.5)
    patches = tokens[:, 1:].reshape(-1, side, side, tokens.shape[-1])
    grid = patches.reshape(-1, 2, side // 2, 2, side // 2, tokens.shape[-1]).mean((2, 4)).flatten(1)
    pixels = frames.permute(0, 3, 1, 2).float() / 255
    return {"mean (RPT)": patches.mean((1, 2)), "cls": tokens[:, 0], "2x2 grid of means": grid,
            "keypoints": spatial_soft_argmax(tokens[:, 1:], side),
            "pixels 8x8": torch.nn.functional.interpolate(pixels, size=8, mode="area").flatten(1),
            "pixels 16x16": torch.nn.functional.interpolate(pixels, size=16, mode="area").flatten(1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", required=True, help="ENCODER.pt or mvp:CHECKPOINT.pth")
    parser.add_argument("--data", required=True, help="a dataset directory with camera images")
    parser.add_argument("--target", default="object_pos:target", help="probe.privileged_target spec")
    parser.add_argument("--max-steps", type=int, default=3000, help="steps (even subsample)")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    encoder, identity = load_encoder(args.encoder)
    encoder.eval()
    meta = read_meta(args.data)
    data = TensorDict.load_memmap(pathlib.Path(args.data) / meta["data_dir"])
    rows = torch.linspace(0, data.shape[0] - 1, min(args.max_steps, data.shape[0])).round().long().unique()
    subset = data[rows]
    target = privileged_target(subset, args.target)[:, :2]
    per_camera = {cam: pooled_features(encoder, subset.get(image_key(cam)), mean=identity["mean"], std=identity["std"])
                  for cam in meta["cameras"]}
    print(f"encoder {identity['name']} ({identity.get('source', {}).get('steps_done', '?')} MAE steps), "
          f"{args.data}, target {args.target} xy, {len(rows)} steps")
    print(f"{'features':<20} {'dims':>6} {'test R2':>8} {'train R2':>9}")
    for pooling in next(iter(per_camera.values())):
        features = torch.cat([per_camera[cam][pooling] for cam in meta["cameras"]], -1)
        result = linear_probe(features, target, subset.get(EPISODE_KEY))
        print(f"{pooling:<20} {features.shape[1]:>6} {result['r2']:>8.3f} {result['train_r2']:>9.3f}")


if __name__ == "__main__":
    main()
