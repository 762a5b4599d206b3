"""Vision: ViT encoder, checkpoint loading, MAE, LatentVisionTransform, probe, encode-once."""

import hashlib
import json
import os

import pytest
import torch
from tensordict import TensorDict

from rpt_torchrl.data import CollectConfig, DatasetError, collect, load_dataset
from rpt_torchrl.keys import CAMERAS, LATENT_KEY, image_key
from rpt_torchrl.vision import (
    ARCHS,
    MAE,
    CheckpointError,
    LatentVisionTransform,
    MAEConfig,
    ViTArch,
    ViTEncoder,
    encode_dataset,
    infer_arch,
    linear_probe,
    load_encoder,
    load_mvp_encoder,
    normalize_frames,
    pretrain_mae,
    save_encoder,
)
from rpt_torchrl.vision.checkpoint import arch_from_filename, clean_state_dict, sha256_file

TINY = {"embed_dim": 32, "depth": 2, "num_heads": 2, "image_size": 32, "patch_size": 8}


def tiny_encoder(seed: int = 0, **overrides) -> ViTEncoder:
    torch.manual_seed(seed)
    return ViTEncoder(**(TINY | overrides)).eval()


def shapes_of(arch: ViTArch) -> dict:
    """A state dict of ``arch``'s shapes on the meta device: free even for ViT-L."""
    with torch.device("meta"):
        encoder = ViTEncoder.from_arch(arch)
    return encoder.state_dict()


def frames(*batch, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {cam: torch.randint(0, 256, (*batch, size, size, 3), dtype=torch.uint8, generator=g) for cam in CAMERAS}


def pixels_td(*batch, size=32, seed=0):
    return TensorDict({"observation": {"image": frames(*batch, size=size, seed=seed)}}, list(batch))


@pytest.fixture(scope="module")
def pick_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("vision") / "pick"
    collect(CollectConfig("pick", 2, image_size=32), out, progress=False)
    return out


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("enc") / "tiny.pt"
    return save_encoder(path, tiny_encoder(), source={"method": "test"})


class TestViTEncoder:
    def test_names_are_timm_names(self):
        keys = set(tiny_encoder().state_dict())
        expected = {"cls_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight",
                    "norm.bias"}
        for i in range(2):
            for part in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
                expected |= {f"blocks.{i}.{part}.weight", f"blocks.{i}.{part}.bias"}
        assert keys == expected
        sd = tiny_encoder().state_dict()
        assert sd["pos_embed"].shape == (1, 1 + 16, 32)  # CLS included
        assert sd["blocks.0.attn.qkv.weight"].shape == (96, 32) and sd["blocks.0.mlp.fc1.weight"].shape == (128, 32)

    def test_named_archs(self):
        assert {n: (a.embed_dim, a.depth, a.num_heads) for n, a in ARCHS.items()} == {
            "vit_tiny": (192, 12, 3), "vit_small": (384, 12, 12), "vit_base": (768, 12, 12),
            "vit_large": (1024, 24, 16)}
        enc = ViTEncoder.from_name("vit_tiny", image_size=64, patch_size=8, pool="cls")
        assert enc.embed_dim == 192 and enc.arch.num_patches == 64 and enc.pool == "cls"
        assert enc.blocks[0].norm1.eps == 1e-6

    def test_pools_match_manual_computation(self):
        mean_enc = tiny_encoder()
        cls_enc = tiny_encoder(pool="cls")
        x = torch.randn(3, 3, 32, 32)
        tokens = mean_enc.forward_tokens(x)
        assert tokens.shape == (3, 17, 32)
        torch.testing.assert_close(mean_enc(x), tokens[:, 1:].mean(1))
        torch.testing.assert_close(cls_enc(x), tokens[:, 0])
        assert not torch.allclose(mean_enc(x), cls_enc(x))
        # The normed tokens are the final LayerNorm applied to the last block's output.
        manual = torch.cat([(mean_enc.cls_token + mean_enc.pos_embed[:, :1]).expand(3, -1, -1),
                            mean_enc.patch_embed(x) + mean_enc.pos_embed[:, 1:]], 1)
        for block in mean_enc.blocks:
            manual = block(manual)
        torch.testing.assert_close(tokens, mean_enc.norm(manual))

    def test_keypoints_pool(self):
        from rpt_torchrl.vision.vit import spatial_soft_argmax

        enc = tiny_encoder(pool="keypoints")
        assert enc.latent_dim == 64 and enc.embed_dim == 32
        x = torch.randn(3, 3, 32, 32)
        keypoints = enc(x)
        assert keypoints.shape == (3, 64) and keypoints.abs().max() <= 1.0
        torch.testing.assert_close(keypoints, spatial_soft_argmax(enc.forward_tokens(x)[:, 1:], 4))
        # A feature that fires at one patch points there; moving it moves the keypoint, in grid units.
        patches = torch.zeros(2, 16, 1)
        patches[0, 4 * 0 + 3, 0] = 50.0  # row 0, column 3
        patches[1, 4 * 2 + 1, 0] = 50.0  # row 2, column 1
        expected = torch.tensor([[-1.0, 1.0], [1 / 3, -1 / 3]])
        sharp = spatial_soft_argmax(patches, 4, temperature=0.05).view(2, 2)
        torch.testing.assert_close(sharp, expected, atol=1e-3, rtol=0)
        soft = spatial_soft_argmax(patches, 4).view(2, 2)  # pulled toward the centre, same direction
        assert torch.all(soft.sign() == expected.sign()) and torch.all(soft.abs() < expected.abs())
        # A constant channel carries no position: its keypoint is the grid centre.
        torch.testing.assert_close(spatial_soft_argmax(torch.ones(1, 16, 1), 4), torch.zeros(1, 2))
        with pytest.raises(ValueError, match=r"patches must be \[B, 16, D\]"):
            spatial_soft_argmax(torch.zeros(1, 9, 1), 4)

    def test_visible_tokens(self):
        enc = tiny_encoder()
        x = torch.randn(2, 3, 32, 32)
        everything = torch.arange(16).expand(2, 16)
        torch.testing.assert_close(enc.forward_visible(x, everything), enc.forward_tokens(x))
        assert enc.forward_visible(x, torch.tensor([[0, 5, 9], [1, 2, 3]])).shape == (2, 4, 32)

    def test_pos_embed_is_fixed_sincos(self):
        enc = tiny_encoder()
        assert not enc.pos_embed.requires_grad
        assert torch.all(enc.pos_embed[0, 0] == 0)
        # Half of the channels code the column, half the row: patches in one row share the row half.
        pe = enc.pos_embed[0, 1:].view(4, 4, 32)
        torch.testing.assert_close(pe[0, 0, 16:], pe[0, 3, 16:])
        torch.testing.assert_close(pe[0, 0, :16], pe[3, 0, :16])

    def test_bad_inputs(self):
        enc = tiny_encoder()
        with pytest.raises(ValueError, match=r"expects normalized images \[B, 3, 32, 32\]"):
            enc(torch.randn(1, 3, 64, 64))
        with pytest.raises(ValueError, match="not divisible by num_heads"):
            ViTEncoder(embed_dim=30, depth=1, num_heads=4, image_size=32, patch_size=8)
        with pytest.raises(ValueError, match="pool='max' is unknown"):
            ViTEncoder(**TINY, pool="max")
        with pytest.raises(ValueError, match="arch 'vit_huge' is unknown"):
            ViTEncoder.from_name("vit_huge")


class TestCheckpoint:
    @pytest.mark.parametrize(
        "name,size", [("vit_small", 224), ("vit_small", 256), ("vit_base", 224), ("vit_base", 256),
                      ("vit_large", 224), ("vit_large", 256)])
    def test_infer_arch(self, name, size):
        base = ARCHS[name]
        arch = ViTArch(base.embed_dim, base.depth, base.num_heads, image_size=size)
        inferred = infer_arch(shapes_of(arch))
        assert inferred == arch

    def test_file_name_hints(self):
        assert arch_from_filename("mae_pretrain_egosoup_vit_base.pth") == "vit_base"
        assert arch_from_filename("mae_pretrain_hoi_vit_small.pth") == "vit_small"
        assert arch_from_filename("vits-mae-hoi.pth") == "vit_small"
        assert arch_from_filename("vitb-mae-egosoup.pth") == "vit_base"
        assert arch_from_filename("vitl-mae-egosoup.pth") == "vit_large"
        base = shapes_of(ARCHS["vit_base"])
        assert infer_arch(base, name_hint="vit_base").num_heads == 12
        with pytest.raises(CheckpointError, match="the name says vit_small .* but the weights have dim 768"):
            infer_arch(base, name_hint="vit_small")

    def test_width_without_a_head_count(self):
        with pytest.raises(CheckpointError, match="embed_dim=32 is not a named architecture's width"):
            infer_arch(tiny_encoder().state_dict())

    def _roundtrip(self, tmp_path, payload, name="ckpt.pth", **kwargs):
        path = tmp_path / name
        torch.save(payload, path)
        return load_mvp_encoder(path, **kwargs)

    def test_model_dict_with_decoder_keys_round_trip(self, tmp_path):
        enc = tiny_encoder(seed=3)
        sd = dict(enc.state_dict())
        sd["mask_token"] = torch.zeros(1, 1, 16)
        sd["decoder_embed.weight"] = torch.zeros(16, 32)
        sd["decoder_pred.bias"] = torch.zeros(192)
        loaded = self._roundtrip(tmp_path, {"model": sd, "epoch": 10}, arch=ViTArch(**TINY))
        x = torch.randn(2, 3, 32, 32)
        torch.testing.assert_close(loaded(x), enc(x))
        assert not loaded.training

    def test_bare_state_dict_with_prefix(self, tmp_path):
        enc = tiny_encoder(seed=4)
        sd = {f"module.{k}": v for k, v in enc.state_dict().items()}
        loaded = self._roundtrip(tmp_path, sd, arch=TINY, pool="cls")
        x = torch.randn(2, 3, 32, 32)
        torch.testing.assert_close(loaded(x), enc.forward_tokens(x)[:, 0])

    def test_prefix_kept_unless_shared_by_all(self):
        sd = {"encoder.x": torch.zeros(1), "cls_token": torch.zeros(1)}
        assert set(clean_state_dict(sd)) == {"encoder.x", "cls_token"}

    def test_inferred_arch_end_to_end(self, tmp_path):
        torch.manual_seed(0)
        enc = ViTEncoder.from_name("vit_tiny", image_size=32, patch_size=16).eval()
        loaded = self._roundtrip(tmp_path, {"model": enc.state_dict()}, name="vit_tiny_test.pth")
        assert loaded.arch == enc.arch
        x = torch.randn(1, 3, 32, 32)
        torch.testing.assert_close(loaded(x), enc(x))

    def test_missing_key_is_named(self, tmp_path):
        sd = dict(tiny_encoder().state_dict())
        del sd["blocks.1.mlp.fc2.bias"]
        with pytest.raises(CheckpointError, match=r"missing keys \['blocks.1.mlp.fc2.bias'\]"):
            self._roundtrip(tmp_path, {"model": sd}, arch=TINY)

    def test_unexpected_and_misshaped_keys_are_named(self, tmp_path):
        sd = dict(tiny_encoder().state_dict())
        sd["fc_norm.weight"] = torch.ones(32)
        sd["head.bias"] = torch.ones(10)
        sd["norm.bias"] = torch.zeros(31)
        with pytest.raises(CheckpointError) as err:
            self._roundtrip(tmp_path, sd, arch=TINY)
        message = str(err.value)
        assert "unexpected keys ['fc_norm.weight', 'head.bias']" in message
        assert "norm.bias: checkpoint [31] vs encoder [32]" in message

    def test_not_a_checkpoint(self, tmp_path):
        (tmp_path / "x.pth").write_bytes(b"not a torch file")
        with pytest.raises(CheckpointError, match="cannot be read with torch.load"):
            load_mvp_encoder(tmp_path / "x.pth")
        with pytest.raises(CheckpointError, match="does not exist"):
            load_mvp_encoder(tmp_path / "missing.pth")

    def test_our_encoder_file(self, encoder_file, tmp_path):
        encoder, identity = load_encoder(str(encoder_file))
        assert identity["sha256"] == hashlib.sha256(encoder_file.read_bytes()).hexdigest()
        assert identity["kind"] == "rpt_torchrl.vit" and identity["arch"] == ViTArch(**TINY).to_dict()
        assert identity["pool"] == "mean" and identity["image_size"] == 32 and identity["embed_dim"] == 32
        assert identity["mean"] == [0.485, 0.456, 0.406] and identity["source"] == {"method": "test"}
        x = torch.randn(2, 3, 32, 32)
        torch.testing.assert_close(encoder(x), tiny_encoder()(x))
        assert not list(tmp_path.parent.glob("*.tmp"))
        # An MVP file named as ours, or ours named as MVP's, says what to do.
        torch.save({"model": tiny_encoder().state_dict()}, tmp_path / "mvp.pth")
        with pytest.raises(CheckpointError, match="pass 'mvp:"):
            load_encoder(str(tmp_path / "mvp.pth"))

    def test_mvp_spec(self, tmp_path):
        torch.manual_seed(0)
        enc = ViTEncoder.from_name("vit_tiny", image_size=32, patch_size=16)
        torch.save({"model": enc.state_dict()}, tmp_path / "mae_vit_tiny.pth")
        loaded, identity = load_encoder(f"mvp:{tmp_path / 'mae_vit_tiny.pth'}", pool="cls")
        assert identity["kind"] == "mvp" and identity["pool"] == "cls" and identity["embed_dim"] == 192
        assert identity["name"] == "mae_vit_tiny.pth"


class TestMAE:
    def test_masking(self):
        mae = MAE(tiny_encoder(), decoder_dim=16, decoder_depth=1, decoder_heads=2)
        keep, mask, restore = mae.random_masking(5)
        assert keep.shape == (5, 4) and mask.shape == (5, 16)
        assert torch.all(mask.sum(1) == 12)
        # Kept patches are exactly the unmasked ones.
        assert torch.all(torch.gather(mask, 1, keep) == 0)

    def test_patchify(self):
        mae = MAE(tiny_encoder(), decoder_dim=16, decoder_depth=1, decoder_heads=2)
        x = torch.randn(2, 3, 32, 32)
        p = mae.patchify(x)
        assert p.shape == (2, 16, 192)
        # Patch 5 is row 1, column 1: pixels [8:16, 8:16], stored (p, q, c).
        torch.testing.assert_close(p[0, 5], x[0, :, 8:16, 8:16].permute(1, 2, 0).reshape(-1))

    def test_decoder_names_are_dropped_on_loading(self):
        mae = MAE(tiny_encoder(), decoder_dim=16, decoder_depth=1, decoder_heads=2)
        sd = {f"{k}" if not k.startswith("encoder.") else k[len("encoder."):]: v for k, v in mae.state_dict().items()}
        assert {k for k in sd if k.startswith("decoder_")} and "mask_token" in sd
        assert set(clean_state_dict(sd)) == set(tiny_encoder().state_dict())

    def test_loss_decreases_on_a_fixed_batch(self):
        torch.manual_seed(0)
        mae = MAE(tiny_encoder(), decoder_dim=32, decoder_depth=1, decoder_heads=2)
        opt = torch.optim.AdamW(mae.parameters(), lr=2e-3)
        x = normalize_frames(frames(8)["hand"])
        g = torch.Generator().manual_seed(0)
        losses = []
        for _ in range(25):
            loss, _, _ = mae(x, generator=g)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert sum(losses[-5:]) / 5 < 0.9 * sum(losses[:5]) / 5

    def test_absolute_pixel_targets(self):
        torch.manual_seed(0)
        x = torch.randn(2, 3, 32, 32)
        normalized = MAE(tiny_encoder(), decoder_dim=16, decoder_depth=1, decoder_heads=2)
        absolute = MAE(tiny_encoder(), decoder_dim=16, decoder_depth=1, decoder_heads=2, norm_pix_loss=False)
        absolute.load_state_dict(normalized.state_dict())
        g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
        loss_n, pred_n, mask = normalized(x, generator=g1)
        loss_a, pred_a, _ = absolute(x, generator=g2)
        torch.testing.assert_close(pred_n, pred_a)  # same model, same masks: only the target differs
        expected = (((pred_a - absolute.patchify(x)) ** 2).mean(-1) * mask).sum() / mask.sum()
        torch.testing.assert_close(loss_a, expected)
        assert not torch.isclose(loss_a, loss_n)

    def test_config_is_validated(self):
        with pytest.raises(ValueError, match="mask_ratio"):
            MAEConfig(mask_ratio=1.0)
        with pytest.raises(ValueError, match="pool='max' is unknown"):
            MAEConfig(pool="max")

    def test_pretrain_writes_a_loadable_encoder_and_a_curve(self, pick_dataset, tmp_path):
        config = MAEConfig(arch="vit_tiny", depth=1, image_size=32, patch_size=8, steps=4, batch_size=8,
                           decoder_dim=32, decoder_depth=1, norm_pix_loss=False, mask_ratio=0.5, pool="keypoints")
        result = pretrain_mae([pick_dataset], tmp_path / "enc.pt", config, progress=False)
        assert len(result["losses"]) == 4 and all(torch.isfinite(torch.tensor(result["losses"])))
        assert result["loss_png"].exists() and result["loss_png"].read_bytes()[:4] == b"\x89PNG"
        encoder, identity = load_encoder(str(tmp_path / "enc.pt"))
        assert encoder.arch.depth == 1 and encoder.embed_dim == 192
        assert encoder.pool == "keypoints" and identity["latent_dim"] == 384  # the file keeps its pooling
        assert identity["source"]["datasets"][0]["cameras"] == list(CAMERAS)
        assert identity["source"]["steps_done"] == 4 and "final_loss" in identity["source"]
        assert identity["source"]["config"]["norm_pix_loss"] is False and identity["source"]["config"]["mask_ratio"] == 0.5

    def test_pretrain_runs_on_the_shared_loop_and_resumes_exactly(self, pick_dataset, tmp_path, monkeypatch):
        import rpt_torchrl.train.optim as optim
        import rpt_torchrl.vision.mae as mae

        schedule, figures = [], []
        warmup_cosine, save_figure = optim.warmup_cosine, mae.save_figure_atomic
        monkeypatch.setattr(optim, "warmup_cosine", lambda s, **kw: (schedule.append(s), warmup_cosine(s, **kw))[1])
        monkeypatch.setattr(mae, "save_figure_atomic", lambda fig, path: (figures.append(path), save_figure(fig, path))[1])
        config = MAEConfig(arch="vit_tiny", depth=1, image_size=32, patch_size=8, steps=6, batch_size=4,
                           warmup_steps=2, decoder_dim=32, decoder_depth=1, save_every=2)
        full = pretrain_mae([pick_dataset], tmp_path / "a.pt", config, progress=False, run_dir=tmp_path / "run_a")
        assert sorted(set(schedule)) == list(range(7))  # the loop's one learning-rate schedule, at every step
        assert figures == [tmp_path / "a.loss.png"]  # the curve through the atomic writer
        cut = pretrain_mae([pick_dataset], tmp_path / "b.pt", config, progress=False, run_dir=tmp_path / "run_b",
                           stop_after=3)
        assert not cut["finished"] and len(cut["losses"]) == 3
        torch.manual_seed(123)  # the checkpoint restores every random state, the frame/mask generator too
        resumed = pretrain_mae([pick_dataset], tmp_path / "b.pt", config, progress=False, run_dir=tmp_path / "run_b",
                               resume=True)
        assert resumed["finished"] and resumed["losses"] == full["losses"]
        a, b = (torch.load(tmp_path / f"{n}.pt", weights_only=True)["model"] for n in "ab")
        assert all(torch.equal(a[k], b[k]) for k in a)
        # the same weights make the same file (no wall time in it): its digest, which evaluations record, names them
        assert sha256_file(tmp_path / "a.pt") == sha256_file(tmp_path / "b.pt")
        with pytest.raises(ValueError, match="--resume"):
            pretrain_mae([pick_dataset], tmp_path / "b.pt", config, progress=False, run_dir=tmp_path / "run_b")

    def test_warmup_longer_than_the_run_is_refused(self):
        with pytest.raises(ValueError, match=r"warmup_steps=50 must be in \[0, steps=20\]"):
            MAEConfig(steps=20, warmup_steps=50)


class TestLatentVisionTransform:
    def test_no_env_any_batch_dims_matches_manual(self):
        enc = tiny_encoder()
        t = LatentVisionTransform(enc)
        for batch in ((), (5,), (2, 3)):
            td = t(pixels_td(*batch, size=32))
            latent = td[LATENT_KEY]
            assert latent.shape == (*batch, 3, 32) and latent.dtype == torch.float32
            assert td[image_key("hand")].dtype == torch.uint8  # kept, untouched
            with torch.no_grad():
                for i, cam in enumerate(CAMERAS):
                    x = normalize_frames(td[image_key(cam)].reshape(-1, 32, 32, 3))
                    torch.testing.assert_close(latent[..., i, :].reshape(-1, 32), enc(x))

    def test_resizes_to_the_encoder_size(self):
        enc = tiny_encoder()
        td = LatentVisionTransform(enc, in_keys=[image_key("left")])(pixels_td(2, size=64))
        assert td[LATENT_KEY].shape == (2, 1, 32)
        with pytest.raises(ValueError, match="differs from the encoder's image_size=32"):
            LatentVisionTransform(enc, image_size=64)

    def test_frozen(self):
        enc = tiny_encoder().train()
        t = LatentVisionTransform(enc)
        t.train()
        assert not t.encoder.training and not any(p.requires_grad for p in t.encoder.parameters())
        td = pixels_td(2)
        assert not t(td)[LATENT_KEY].requires_grad

    def test_del_keys(self):
        td = LatentVisionTransform(tiny_encoder(), del_keys=True)(pixels_td(2))
        assert set(td.keys(True, True)) == {LATENT_KEY}

    def test_missing_camera(self):
        td = TensorDict({"observation": {"image": {"hand": frames(1)["hand"]}}}, [1])
        with pytest.raises(KeyError, match=r"camera entries \[.*left.*right.*\] are missing .*hand.*pass in_keys"):
            LatentVisionTransform(tiny_encoder())(td)
        from rpt_torchrl.envs import make_env

        env = make_env("pick", cameras=("hand",), image_size=32, seed=0)
        with pytest.raises(ValueError, match=r"the env has no observation \[\('observation', 'image', 'left'\)\]"):
            env.append_transform(LatentVisionTransform(tiny_encoder(), in_keys=[image_key("hand"), image_key("left")]))
            env.observation_spec  # noqa: B018  -- specs are computed when first read

    def test_cameras_are_stacked_by_torchrl_stack(self):
        """TorchRL's ``Stack`` (not a hand-written stacker) builds ``[*, n_cams, H, W, 3]``; latents are unchanged."""
        from torchrl.envs.transforms import Stack
        from torchrl.envs.utils import check_env_specs

        from rpt_torchrl.envs import make_env

        t = LatentVisionTransform(tiny_encoder(), in_keys=_KEYS)
        stack = t.transforms[0]
        assert type(stack) is Stack and stack.in_keys == _KEYS and stack.out_keys == [LATENT_KEY] and stack.dim == -4
        env = make_env("pick", cameras=("hand", "left"), image_size=32, seed=0).append_transform(t)
        check_env_specs(env)
        td = env.rollout(2)
        with torch.no_grad():
            for i, key in enumerate(_KEYS):  # token i is camera i's frame through the encoder
                torch.testing.assert_close(td[LATENT_KEY][:, i], tiny_encoder()(normalize_frames(td[key])))

    def test_env(self):
        from torchrl.envs.utils import check_env_specs

        from rpt_torchrl.envs import make_env

        env = make_env("pick", cameras=("hand", "right"), image_size=32, seed=0)
        env.append_transform(LatentVisionTransform(tiny_encoder(), in_keys=[image_key("hand"), image_key("right")],
                                                   del_keys=True))
        check_env_specs(env)
        spec = env.observation_spec[LATENT_KEY]
        assert spec.shape == (2, 32) and spec.dtype == torch.float32
        assert image_key("hand") not in env.observation_spec.keys(True, True)
        td = env.rollout(3)
        assert td[LATENT_KEY].shape == (3, 2, 32) and td[("next", *LATENT_KEY)].shape == (3, 2, 32)
        assert ("observation", "image") not in td.keys(True)

    def test_env_with_keypoints(self):
        from torchrl.envs.utils import check_env_specs

        from rpt_torchrl.envs import make_env

        env = make_env("pick", cameras=("left",), image_size=32, seed=0)
        env.append_transform(LatentVisionTransform(tiny_encoder(pool="keypoints"), in_keys=[image_key("left")]))
        check_env_specs(env)
        assert env.observation_spec[LATENT_KEY].shape == (1, 64)

    def test_serial_env(self):
        from torchrl.envs import SerialEnv, TransformedEnv
        from torchrl.envs.utils import check_env_specs

        env = TransformedEnv(SerialEnv(2, _camera_env), LatentVisionTransform(tiny_encoder(), in_keys=_KEYS))
        check_env_specs(env)
        assert env.observation_spec[LATENT_KEY].shape == (2, 2, 32)
        assert env.rollout(2)[LATENT_KEY].shape == (2, 2, 2, 32)
        env.close()

    @pytest.mark.slow
    def test_parallel_env(self):
        from torchrl.envs import ParallelEnv
        from torchrl.envs.utils import check_env_specs

        env = ParallelEnv(2, _latent_env)
        try:
            check_env_specs(env)
            assert env.rollout(2)[LATENT_KEY].shape == (2, 2, 2, 32)
        finally:
            env.close()

    def test_replay_buffer_batch_time(self):
        from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

        n = 40
        data = pixels_td(n)
        data["episode"] = torch.arange(n) // 10
        enc = tiny_encoder()
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(n),
            sampler=SliceSampler(slice_len=4, traj_key="episode", output_layout="batch_time"),
            batch_size=12,
            transform=LatentVisionTransform(enc, del_keys=True),
        )
        rb.extend(data)
        sample = rb.sample()
        assert sample.shape == (3, 4) and sample[LATENT_KEY].shape == (3, 4, 3, 32)
        assert ("observation", "image") not in sample.keys(True)
        # The stored images are untouched: the transform runs on the sampled copy.
        assert rb.storage[:][image_key("hand")].dtype == torch.uint8


_KEYS = [image_key("hand"), image_key("left")]


def _camera_env():
    from rpt_torchrl.envs import make_env

    return make_env("pick", cameras=("hand", "left"), image_size=32, seed=0)


def _latent_env():
    env = _camera_env()
    env.append_transform(LatentVisionTransform(tiny_encoder(), in_keys=_KEYS))
    return env


class TestProbe:
    def test_known_answers(self):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(600, 8, generator=g)
        episodes = torch.arange(600) // 20
        y = x[:, :3] @ torch.randn(3, 2, generator=g) + 0.1 * torch.randn(600, 2, generator=g)
        good = linear_probe(x, y, episodes)
        assert good["r2"] > 0.95 and good["num_train"] + good["num_test"] == 600
        assert good["num_test"] % 20 == 0  # whole episodes held out
        noise = linear_probe(torch.randn(600, 8, generator=g), y, episodes)
        assert noise["r2"] < 0.1
        with pytest.raises(ValueError, match="at least 2 episodes"):
            linear_probe(x, y, torch.zeros(600, dtype=torch.long))


class TestEncode:
    @pytest.fixture(scope="class")
    def encoded(self, pick_dataset, encoder_file, tmp_path_factory):
        dst = tmp_path_factory.mktemp("encoded") / "pick"
        meta = encode_dataset(pick_dataset, dst, str(encoder_file), batch_size=7, progress=False)
        return dst, meta

    def test_latents_equal_the_transform(self, encoded, pick_dataset, encoder_file):
        dst, meta = encoded
        rb = load_dataset(dst)
        data = rb.storage[:]
        source = load_dataset(pick_dataset).storage[:]
        assert data[LATENT_KEY].shape == (meta["num_steps"], 3, 32) and data[LATENT_KEY].dtype == torch.float32
        assert ("observation", "image") not in data.keys(True)
        encoder, _ = load_encoder(str(encoder_file))
        expected = LatentVisionTransform(encoder)(source.select(*[image_key(c) for c in CAMERAS]).to_tensordict())
        torch.testing.assert_close(data[LATENT_KEY].clone(), expected[LATENT_KEY])
        torch.testing.assert_close(data["action"].clone(), source["action"].clone())

    def test_meta(self, encoded, pick_dataset, encoder_file):
        dst, meta = encoded
        on_disk = json.loads((dst / "meta.json").read_text())
        assert on_disk == json.loads(json.dumps(meta))
        enc = meta["encoder"]
        assert enc["sha256"] == hashlib.sha256(encoder_file.read_bytes()).hexdigest()
        assert enc["cameras"] == list(CAMERAS) and enc["pool"] == "mean" and enc["image_size"] == 32
        assert enc["arch"]["embed_dim"] == 32 and meta["latent_dim"] == 32
        assert meta["source"] == str(pick_dataset.resolve()) and meta["task"] == "pick"
        assert len(meta["statistics"]["latent"]["mean"]) == 32
        latents = load_dataset(dst).storage[:][LATENT_KEY].reshape(-1, 32).double()
        torch.testing.assert_close(torch.tensor(meta["statistics"]["latent"]["mean"], dtype=torch.double),
                                   latents.mean(0))
        assert not [p for p in dst.parent.iterdir() if p.name.startswith(".")]  # no temp folder left

    def test_same_encoding_is_a_no_op(self, encoded, pick_dataset, encoder_file):
        dst, meta = encoded
        stamp = os.stat(dst / "meta.json").st_mtime_ns
        assert encode_dataset(pick_dataset, dst, str(encoder_file), progress=False) == json.loads(
            json.dumps(meta))
        assert os.stat(dst / "meta.json").st_mtime_ns == stamp

    def test_refuses_to_overwrite(self, encoded, pick_dataset, tmp_path):
        dst, _ = encoded
        other = save_encoder(tmp_path / "other.pt", tiny_encoder(seed=1))
        stamp = os.stat(dst / "meta.json").st_mtime_ns
        with pytest.raises(DatasetError, match="refusing to overwrite"):
            encode_dataset(pick_dataset, dst, str(other), progress=False)
        assert os.stat(dst / "meta.json").st_mtime_ns == stamp
        (tmp_path / "half").mkdir()
        with pytest.raises(DatasetError, match="not a finished dataset"):
            encode_dataset(pick_dataset, tmp_path / "half", str(other), progress=False)

    def test_interrupted_encoding_leaves_nothing(self, pick_dataset, encoder_file, tmp_path, monkeypatch):
        import rpt_torchrl.vision.encode as encode

        def ctrl_c(*args, **kwargs):
            raise KeyboardInterrupt

        monkeypatch.setattr(encode, "write_json_atomic", ctrl_c)  # the last write before the rename
        with pytest.raises(KeyboardInterrupt):
            encode_dataset(pick_dataset, tmp_path / "enc", str(encoder_file), progress=False)
        assert list(tmp_path.iterdir()) == []  # neither the destination nor a temporary folder

    def test_keep_images_and_mvp_spec(self, pick_dataset, tmp_path):
        torch.manual_seed(0)
        enc = ViTEncoder.from_name("vit_tiny", image_size=32, patch_size=16)
        torch.save({"model": enc.state_dict()}, tmp_path / "vit_tiny.pth")
        meta = encode_dataset(pick_dataset, tmp_path / "out", f"mvp:{tmp_path / 'vit_tiny.pth'}", keep_images=True,
                              progress=False)
        data = load_dataset(tmp_path / "out").storage[:]
        assert data[image_key("left")].dtype == torch.uint8 and data[LATENT_KEY].shape[-2:] == (3, 192)
        assert meta["encoder"]["kind"] == "mvp" and meta["images_kept"] is True
        with pytest.raises(DatasetError, match="already an encoded dataset"):
            encode_dataset(tmp_path / "out", tmp_path / "again", f"mvp:{tmp_path / 'vit_tiny.pth'}", progress=False)


class TestCLI:
    def test_pretrain_vision_then_encode(self, pick_dataset, tmp_path, capsys):
        from rpt_torchrl.cli import main

        enc = tmp_path / "enc.pt"
        assert main(["pretrain-vision", "--data", str(pick_dataset), "--out", str(enc), "--arch", "vit_tiny",
                     "--depth", "1", "--image-size", "32", "--patch-size", "8", "--steps", "3", "--batch-size", "4",
                     "--mask-ratio", "0.6", "--no-norm-pix-loss", "--quiet"]) == 0
        assert enc.exists() and enc.with_suffix(".loss.png").exists()
        recorded = load_encoder(str(enc))[1]["source"]["config"]
        assert recorded["mask_ratio"] == 0.6 and recorded["norm_pix_loss"] is False
        assert "3 steps of 4 frames" in capsys.readouterr().out
        out = tmp_path / "encoded"
        assert main(["encode", "--data", str(pick_dataset), "--encoder", str(enc), "--out", str(out), "--quiet"]) == 0
        assert "3 cameras x 192 dims" in capsys.readouterr().out
        assert load_dataset(out).storage[:][LATENT_KEY].shape[-2:] == (3, 192)
        keypoints = tmp_path / "keypoints"
        assert main(["encode", "--data", str(pick_dataset), "--encoder", str(enc), "--out", str(keypoints),
                     "--pool", "keypoints", "--quiet"]) == 0
        assert "(keypoints pool, 3 cameras x 384 dims" in capsys.readouterr().out
        assert load_dataset(keypoints).storage[:][LATENT_KEY].shape[-2:] == (3, 384)
        # A different encoder into the same directory is refused, with the reason on stderr.
        other = save_encoder(tmp_path / "other.pt", tiny_encoder())
        assert main(["encode", "--data", str(pick_dataset), "--encoder", str(other), "--out", str(out),
                     "--quiet"]) == 2
        assert "refusing to overwrite" in capsys.readouterr().err
