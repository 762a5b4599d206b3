"""The sensorimotor Transformer: config, masks, tokenizer, trunk, TensorDict model, loss."""

import pytest
import torch
from tensordict import TensorDict

from rpt_torchrl.models import (
    MaskedSensorimotorModel,
    RPTConfig,
    SensorimotorTokenizer,
    SensorimotorTransformer,
    Trunk,
    causal_mask,
    modality_mask,
    parse_overrides,
    timestep_mask,
    token_mask,
)
from rpt_torchrl.objectives import MaskedPredictionLoss

SMALL = dict(latent_dim=12, hidden_dim=16, num_heads=2, num_blocks=1, context_length=6)


def window(batch=3, steps=6, latent_dim=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": {"latent": torch.randn(batch, steps, 3, latent_dim, generator=g),
                        "state": torch.randn(batch, steps, 8, generator=g)},
        "action": torch.randn(batch, steps, 8, generator=g),
    }, [batch, steps])


class TestRPTConfig:
    def test_defaults_are_the_paper(self):
        cfg = RPTConfig()
        assert (cfg.hidden_dim, cfg.num_blocks, cfg.num_heads, cfg.mlp_ratio) == (192, 4, 4, 2)
        assert cfg.modalities == ("hand", "left", "right", "state", "action")
        assert cfg.mask_ratio_range == (0.7, 0.9) and cfg.weights == (0.2,) * 5

    @pytest.mark.parametrize("bad, field", [
        (dict(hidden_dim=10, num_heads=4), "num_heads"),
        (dict(masking="random"), "masking"),
        (dict(mask_ratio_range=(0.9, 0.7)), "mask_ratio_range"),
        (dict(modality_weights=(1, 1)), "modality_weights"),
        (dict(latent_dim=0), "latent_dim"),
    ])
    def test_invalid_fields_are_named(self, bad, field):
        with pytest.raises(ValueError, match=field):
            RPTConfig(**bad)

    def test_round_trip_and_overrides(self):
        cfg = RPTConfig(latent_dim=8, **parse_overrides(["hidden_dim=32", "cameras=hand,left", "masking=causal",
                                                         "mask_ratio_range=0.4,0.9", "standardize_latents=false"]))
        assert cfg.cameras == ("hand", "left") and cfg.mask_ratio_range == (0.4, 0.9) and not cfg.standardize_latents
        assert RPTConfig.from_dict(cfg.to_dict()) == cfg
        with pytest.raises(ValueError, match="hidden"):
            parse_overrides(["hiden_dim=3"])
        with pytest.raises(ValueError, match="unknown RPTConfig fields"):
            RPTConfig.from_dict({"depth": 3})


class TestTrunk:
    def test_default_trunk_has_the_papers_size(self):
        cfg = RPTConfig(latent_dim=384)
        trunk = Trunk(cfg.hidden_dim, num_blocks=cfg.num_blocks, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio)
        n = sum(p.numel() for p in trunk.parameters())
        assert n == pytest.approx(1.19e6, rel=0.01)
        assert SensorimotorTransformer(cfg).trunk.state_dict().keys() == trunk.state_dict().keys()


class TestMasks:
    B, T, M = 64, 16, 5

    def gen(self):
        return torch.Generator().manual_seed(0)

    @pytest.mark.parametrize("ratio", [(0.7, 0.9), (0.1, 0.9), (0.4, 0.4)])
    def test_token_ratio_in_range(self, ratio):
        m = token_mask(self.B, self.T, self.M, ratio, generator=self.gen())
        realized = m.float().mean((1, 2))
        slack = 0.5 / (self.T * self.M)
        assert m.shape == (self.B, self.T, self.M) and m.dtype == torch.bool
        assert (realized >= ratio[0] - slack).all() and (realized <= ratio[1] + slack).all()
        assert realized.std() > 0 or ratio[0] == ratio[1]  # one ratio per sample

    def test_timestep_masks_whole_steps(self):
        m = timestep_mask(self.B, self.T, self.M, (0.7, 0.9), generator=self.gen())
        assert (m.all(-1) | ~m.any(-1)).all()
        assert m.any((1, 2)).all() and (~m).any((1, 2)).all()

    def test_modality_masks_whole_modalities(self):
        m = modality_mask(self.B, self.T, self.M, (0.7, 0.9), generator=self.gen())
        assert (m.all(1) | ~m.any(1)).all()
        # at least one modality stays visible even at ratio 0.9 (round(4.5) would mask all five)
        assert (~m.all(1)).any(-1).all()

    def test_causal_masks_a_suffix(self):
        m = causal_mask(self.B, self.T, self.M, (0.7, 0.9), generator=self.gen()).flatten(1)
        # once a token is masked, every later token is: the flat mask is non-decreasing
        assert (m[:, 1:].int() >= m[:, :-1].int()).all()
        assert m[:, -1].all() and not m[:, 0].any()

    def test_reproducible_with_a_generator(self):
        a = token_mask(4, 8, 5, (0.7, 0.9), generator=self.gen())
        b = token_mask(4, 8, 5, (0.7, 0.9), generator=self.gen())
        assert torch.equal(a, b)


class TestTokenizer:
    def test_order_and_shared_positions(self):
        cfg = RPTConfig(**SMALL)
        tok = SensorimotorTokenizer(cfg)
        td = window()
        args = (td["observation", "latent"], td["observation", "state"], td["action"])
        base = tok(*args)
        assert base.shape == (3, 6 * 5, 16)
        state = args[1].clone()
        state[:, 2] += 1.0
        changed = (tok(args[0], state, args[2]) - base).abs().sum((0, 2)) > 0
        assert changed.nonzero().flatten().tolist() == [2 * 5 + 3]  # step 2, modality "state"
        # all tokens of one step share its positional embedding: zero inputs differ only by encoder bias
        zeros = tok(torch.zeros(1, 6, 3, 12), torch.zeros(1, 6, 8), torch.zeros(1, 6, 8)).view(6, 5, 16)
        pos = tok.pos_embed[0, :6, 0]
        assert torch.allclose(zeros - pos[:, None], zeros[:1] - pos[:1, None], atol=1e-6)

    def test_masked_tokens_are_the_modality_mask_token(self):
        cfg = RPTConfig(**SMALL)
        tok = SensorimotorTokenizer(cfg)
        td = window()
        mask = torch.zeros(3, 6, 5, dtype=torch.bool)
        mask[:, :, 4] = True  # every action
        tokens = tok(td["observation", "latent"], td["observation", "state"], td["action"], mask).view(3, 6, 5, 16)
        expected = tok.mask_token[4] + tok.pos_embed[0, :6, 0]
        assert torch.allclose(tokens[:, :, 4], expected.expand(3, 6, 16))
        other = td["action"] + 5.0  # the masked input does not matter
        again = tok(td["observation", "latent"], td["observation", "state"], other, mask).view(3, 6, 5, 16)
        assert torch.allclose(again, tokens)

    def test_statistics_standardize_inputs_and_travel_in_the_state_dict(self):
        cfg = RPTConfig(**SMALL)
        net = SensorimotorTransformer(cfg)
        net.set_statistics({"state": {"mean": torch.full((8,), 2.0), "std": torch.full((8,), 4.0)}})
        targets = net.tokenizer.normalize(torch.zeros(1, 1, 3, 12), torch.full((1, 1, 8), 6.0), torch.zeros(1, 1, 8))
        assert torch.allclose(targets[3], torch.ones(1, 1, 8))
        fresh = SensorimotorTransformer(cfg)
        fresh.load_state_dict(net.state_dict())
        assert bool(fresh.tokenizer.state_norm.is_set) and torch.equal(fresh.tokenizer.state_norm.std, torch.full((8,), 4.0))
        with pytest.raises(ValueError, match="NaN"):
            net.set_statistics({"action": {"mean": torch.full((8,), float("nan")), "std": torch.ones(8)}})

    def test_wrong_camera_count_or_long_window_is_explained(self):
        tok = SensorimotorTokenizer(RPTConfig(**SMALL))
        with pytest.raises(ValueError, match="cameras"):
            tok(torch.zeros(1, 2, 2, 12), torch.zeros(1, 2, 8), torch.zeros(1, 2, 8))
        with pytest.raises(ValueError, match="context_length"):
            tok(torch.zeros(1, 7, 3, 12), torch.zeros(1, 7, 8), torch.zeros(1, 7, 8))


class TestMaskedSensorimotorModel:
    def test_writes_mask_predictions_and_targets(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL))
        td = model(window())
        assert td["rpt", "mask"].shape == (3, 6, 5)
        for m, dim in zip(model.config.modalities, [12, 12, 12, 8, 8]):
            assert td["rpt", "prediction", m].shape == (3, 6, dim) == td["rpt", "target", m].shape
        assert set(model.out_keys) >= {("rpt", "mask"), ("rpt", "prediction", "hand"), ("rpt", "target", "action")}

    def test_uses_a_given_mask_and_custom_keys(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL), state_key="proprio", mask_key="m")
        td = window().rename_key_(("observation", "state"), "proprio")
        mask = torch.zeros(3, 6, 5, dtype=torch.bool)
        mask[:, -1, -1] = True
        assert torch.equal(model(td.set("m", mask))["m"], mask)

    def test_masked_prediction_depends_only_on_visible_inputs(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL)).eval()
        mask = torch.zeros(3, 6, 5, dtype=torch.bool)
        mask[:, 3, 4] = True
        a = model(window().set(("rpt", "mask"), mask))
        b = window()
        b["action"][:, 3] = 100.0
        b = model(b.set(("rpt", "mask"), mask))
        assert torch.allclose(a["rpt", "prediction", "action"][:, 3], b["rpt", "prediction", "action"][:, 3])

    def test_rejects_unbatched_windows(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL))
        with pytest.raises(ValueError, match="window_sampler"):
            model(window()[0])

    def test_a_missing_input_is_named(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL))
        with pytest.raises(KeyError, match="reads \\('observation', 'state'\\), which the input lacks"):
            model(window().exclude(("observation", "state")))

    def test_in_keys_hold_the_optional_mask(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL)).eval()
        td = window().set(("rpt", "mask"), model.sample_mask(3, 6))
        assert ("rpt", "mask") in model.in_keys
        selected = model(td.select(*model.in_keys))
        assert torch.equal(selected["rpt", "prediction", "state"], model(td.clone())["rpt", "prediction", "state"])


class TestMaskedPredictionLoss:
    def setup_method(self):
        torch.manual_seed(0)
        self.model = MaskedSensorimotorModel(RPTConfig(**SMALL))
        self.loss = MaskedPredictionLoss(self.model)
        self.td = self.model(window())

    def total(self, td):
        return sum(v for k, v in self.loss(td).items() if k.startswith("loss_"))

    def scored(self, td):
        return sum(v for k, v in self.loss.score(td).items() if k.startswith("loss_"))

    def test_ignores_unmasked_predictions(self):
        before = self.scored(self.td.clone())
        td = self.td.clone()
        mask = td["rpt", "mask"]
        for m, name in enumerate(self.model.config.modalities):
            pred = td["rpt", "prediction", name]
            noise = torch.where(mask[..., m, None], torch.zeros_like(pred), torch.full_like(pred, float("nan")))
            td["rpt", "prediction", name] = pred + noise  # NaN everywhere unmasked
        assert torch.equal(self.scored(td), before)

    def test_zero_for_a_perfect_prediction(self):
        td = self.td.clone()
        for name in self.model.config.modalities:
            td["rpt", "prediction", name] = td["rpt", "target", name]
        out = self.loss.score(td)
        assert float(out["total"]) == 0.0

    def test_weights_and_total(self):
        weights = (0.0, 0.0, 0.0, 0.0, 1.0)
        model = MaskedSensorimotorModel(RPTConfig(**SMALL, modality_weights=weights))
        loss = MaskedPredictionLoss(model)
        out = loss(window())
        assert out["loss_hand"].item() == 0.0 and out["loss_action"].item() == pytest.approx(float(out["mse_action"]))
        assert float(out["total"]) == pytest.approx(sum(out[f"loss_{m}"].item() for m in model.config.modalities))

    def test_gradient_steps_lower_the_loss(self):
        opt = torch.optim.Adam(self.loss.parameters(), lr=3e-3)
        td = window(batch=8).exclude("rpt")
        td.set(("rpt", "mask"), self.model.sample_mask(8, 6))  # one fixed mask: the batch can be fitted
        first = None
        for _ in range(60):
            value = self.total(td.clone())
            first = first if first is not None else float(value)
            opt.zero_grad()
            value.backward()
            opt.step()
        assert float(value) < 0.9 * first

    def test_set_keys(self):
        model = MaskedSensorimotorModel(RPTConfig(**SMALL), mask_key="m", prediction_key="p", target_key="t")
        loss = MaskedPredictionLoss(model)
        assert loss.tensor_keys.mask == "m" and loss.tensor_keys.prediction == "p"
        assert "loss_state" in loss(window()).keys()
        assert "loss_state" in loss.score(model(window())).keys()

    def test_set_keys_reach_the_model(self):
        loss = MaskedPredictionLoss(MaskedSensorimotorModel(RPTConfig(**SMALL)))
        loss.set_keys(state="proprio", mask="m", prediction=("out", "pred"))
        assert loss.model.in_keys == [("observation", "latent"), "proprio", "action", "m"] == loss.in_keys
        assert ("out", "pred", "state") in loss.model.out_keys
        td = window().rename_key_(("observation", "state"), "proprio")
        mask = torch.zeros(3, 6, 5, dtype=torch.bool)
        mask[:, :, 3] = True  # only states are masked: only their term can be non-zero
        out = loss(td.set("m", mask))
        assert out["loss_state"].item() > 0 and out["loss_action"].item() == 0.0
        with pytest.raises(KeyError, match="proprio"):
            loss(window())  # the model no longer reads ("observation", "state")

    def test_leaves_its_input_unchanged(self):
        td = window().exclude("rpt")
        before = td.clone()
        self.loss(td)
        assert set(td.keys(True, True)) == set(before.keys(True, True))
        assert (td == before).all()
        given = td.set(("rpt", "mask"), self.model.sample_mask(3, 6))
        before = given.clone()
        self.loss(given)
        assert set(given.keys(True, True)) == set(before.keys(True, True)) and (given == before).all()

    def test_twice_on_one_batch_then_backward(self):
        td = window().exclude("rpt").set(("rpt", "mask"), self.model.sample_mask(3, 6))
        first = self.total(td)
        first.backward()
        second = self.total(td)  # runs the model again: nothing of the first call's graph is reused
        second.backward()
        assert torch.equal(first.detach(), second.detach())  # the same mask, the same weights

    def test_validation_scores_given_predictions(self):
        from rpt_torchrl.train.pretrain import masked_validation

        windows = window(batch=5).exclude("rpt")
        figures = masked_validation(self.loss.eval(), windows, batch_size=2)
        assert set(figures) >= {"masked_loss", "mean_baseline", "mse_state"}
        assert set(windows.keys(True, True)) == {("observation", "latent"), ("observation", "state"), "action"}

    def test_refuses_a_bare_network(self):
        with pytest.raises(TypeError, match="MaskedSensorimotorModel\\(net\\)"):
            MaskedPredictionLoss(SensorimotorTransformer(RPTConfig(**SMALL)))
