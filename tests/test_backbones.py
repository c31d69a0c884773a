"""Backbones: the embedded encoder, the hidden-states adapter and the Hugging Face adapter (tiny local config)."""

from __future__ import annotations

from typing import ClassVar

import pytest
import torch
import transformers
from torch import nn

from safefilter.core import InputError
from safefilter.learned import ContextBatch, EmbeddedBackbone, HiddenStatesBackbone, build_backbone, modality_pool
from safefilter.learned.backbones.embedded import EncoderLayer, GroupedTokens, PatchStem, merge_patches
from safefilter.learned.backbones.hf import HFBackbone
from safefilter.learned.backbones.text import hashed_token_batch, hashed_tokens

torch.set_num_threads(1)

STATE_GROUPS = (9, 7, 3)
STATE_DIM = sum(STATE_GROUPS)


def make_batch(instructions: list[str], seed: int = 0, image_size: int = 64) -> ContextBatch:
    generator = torch.Generator().manual_seed(seed)
    n = len(instructions)
    return ContextBatch(
        instructions=instructions,
        states=torch.randn(n, STATE_DIM, generator=generator),
        chunks=torch.randn(n, 5, 7, generator=generator),
        images=torch.randint(0, 256, (n, image_size, image_size, 3), generator=generator, dtype=torch.uint8),
    )


def small_embedded(**overrides: object) -> EmbeddedBackbone:
    torch.manual_seed(0)
    arguments = {"state_dim": STATE_DIM, "state_groups": STATE_GROUPS, "d_model": 32, "n_layers": 2}
    arguments.update(overrides)
    return EmbeddedBackbone(**arguments).eval()


def test_hashed_tokens_are_fixed_and_padded() -> None:
    ids, count = hashed_tokens("Pick the RED block!", vocab_size=4096, max_tokens=6)
    assert count == 4 and ids[4:] == (0, 0)
    # zlib.crc32 is standardized: these ids are the same on every machine and run.
    assert ids[:4] == hashed_tokens("pick the red block", 4096, 6)[0][:4]
    assert all(1 <= i < 4096 for i in ids[:4])
    # crc32(b"pick") = 2580352923 and 1 + 2580352923 mod 4095 = 3334.
    assert ids[0] == 3334
    batch_ids, valid = hashed_token_batch(["a b c", "a"], 4096, 5, trim=True)
    assert batch_ids.shape == (2, 3) and valid.tolist() == [[True, True, True], [True, False, False]]
    assert batch_ids[0, 0] == batch_ids[1, 0]


def test_embedded_shapes_and_masks() -> None:
    backbone = small_embedded()
    batch = make_batch(["push the red box to the goal", "reach"])
    hidden, masks = backbone(batch)
    # T = 7 words (longest instruction) + 16 patches + 3 state tokens + 5 actions.
    assert hidden.shape == (2, 7 + 16 + 3 + 5, 32)
    assert masks["text"].sum(dim=1).tolist() == [7.0, 1.0]
    assert masks["image"].sum(dim=1).tolist() == [16.0, 16.0]
    assert masks["state"].sum(dim=1).tolist() == [3.0, 3.0]
    assert masks["action"].sum(dim=1).tolist() == [5.0, 5.0]
    assert torch.isfinite(hidden).all()
    assert modality_pool(hidden, masks).shape == (2, 4 * 32)


def test_embedded_padding_does_not_change_a_row() -> None:
    backbone = small_embedded()
    batch = make_batch(["push the red box to the goal", "reach"])
    z = modality_pool(*backbone(batch))
    alone = ContextBatch(["reach"], batch.states[1:], batch.chunks[1:], batch.images[1:])
    torch.testing.assert_close(modality_pool(*backbone(alone))[0], z[1], rtol=1e-5, atol=1e-5)


def test_embedded_reads_every_input() -> None:
    backbone = small_embedded()
    batch = make_batch(["open the drawer"])
    base = modality_pool(*backbone(batch))
    for field in ("states", "chunks"):
        changed = ContextBatch(**{**batch.__dict__, field: getattr(batch, field) + 0.5})
        assert not torch.allclose(modality_pool(*backbone(changed)), base)
    changed = ContextBatch(**{**batch.__dict__, "images": 255 - batch.images})
    assert not torch.allclose(modality_pool(*backbone(changed)), base)
    changed = ContextBatch(**{**batch.__dict__, "instructions": ["close the drawer"]})
    assert not torch.allclose(modality_pool(*backbone(changed)), base)


def test_cached_token_rows_made_while_scoring_serve_training() -> None:
    with torch.inference_mode():
        hashed_token_batch(["cached while scoring"], 4096, 16)
    ids, _ = hashed_token_batch(["cached while scoring"], 4096, 16)
    assert not ids.is_inference()
    backbone = small_embedded(use_image=False)
    hidden, _ = backbone(ContextBatch(["cached while scoring"], torch.zeros(1, STATE_DIM), torch.zeros(1, 5, 7)))
    hidden.sum().backward()  # autograd accepts the cached row


def test_embedded_without_image_and_empty_instruction() -> None:
    backbone = small_embedded(use_image=False)
    assert not backbone.uses_image
    batch = ContextBatch([""], torch.zeros(1, STATE_DIM), torch.zeros(1, 5, 7))
    hidden, masks = backbone(batch)
    assert hidden.shape == (1, 0 + 3 + 5, 32)
    z = modality_pool(hidden, masks)
    # No words and no image: the text and image summaries are the paper's zero vectors.
    assert torch.equal(z[0, :64], torch.zeros(64)) and z[0, 64:].abs().sum() > 0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"images": None}, "batch.images"),
        ({"images": torch.zeros(1, 32, 32, 3, dtype=torch.uint8)}, "batch.images"),
        ({"images": torch.zeros(1, 64, 64, 3)}, "uint8"),
        ({"chunks": torch.zeros(1, 4, 7)}, "K = 5"),
        ({"chunks": torch.zeros(1, 5, 6)}, "action dimension 7"),
        ({"states": torch.zeros(1, STATE_DIM + 1)}, "S = 19"),
        ({"instructions": ["a", "b"]}, "batch.instructions"),
    ],
)
def test_embedded_bad_inputs_raise(change: dict, message: str) -> None:
    batch = make_batch(["reach"])
    with pytest.raises(InputError, match=message):
        small_embedded()(ContextBatch(**{**batch.__dict__, **change}))


def test_embedded_bad_configuration_raises() -> None:
    with pytest.raises(InputError, match="state_groups"):
        EmbeddedBackbone(state_dim=10, state_groups=(4, 4))
    with pytest.raises(InputError, match="n_heads"):
        EmbeddedBackbone(state_dim=10, d_model=30, n_heads=4)
    with pytest.raises(InputError, match="patch"):
        EmbeddedBackbone(state_dim=10, patch=12)


def test_embedded_config_rebuilds_the_same_function() -> None:
    backbone = small_embedded()
    rebuilt = build_backbone(backbone.config())
    assert rebuilt.config() == backbone.config()
    rebuilt.load_state_dict(backbone.state_dict())
    batch = make_batch(["stack the blocks"])
    torch.testing.assert_close(rebuilt.eval()(batch)[0], backbone(batch)[0])


def test_embedded_trainable_and_freeze() -> None:
    backbone = small_embedded().train()
    batch = make_batch(["pick the cube", "push"])
    hidden, masks = backbone(batch)
    modality_pool(hidden, masks).square().sum().backward()
    for name in ("image_stem.stages.0.weight", "state_embed.weight", "action_embed.weight", "encoder.1.ff2.weight"):
        gradient = dict(backbone.named_parameters())[name].grad
        assert gradient is not None and gradient.abs().sum() > 0, name
    assert backbone.trainable
    backbone.freeze()
    assert not backbone.trainable and not any(p.requires_grad for p in backbone.parameters())
    backbone.unfreeze()
    assert backbone.trainable


def test_patch_stem_equals_strided_convolutions() -> None:
    torch.manual_seed(1)
    stem = PatchStem(d_model=16, patch=16)
    convs = [nn.Conv2d(c_in, c_out, f, f) for f, c_in, c_out in ((4, 3, 24), (2, 24, 48), (2, 48, 16))]
    for conv, stage in zip(convs, stem.stages):
        # merge_patches lays a block out as (row, column, channel): Conv2d weight (out, C, f, f) -> (out, f, f, C).
        out_channels, in_channels, f, _ = conv.weight.shape
        with torch.no_grad():
            stage.weight.copy_(conv.weight.permute(0, 2, 3, 1).reshape(out_channels, f * f * in_channels))
            stage.bias.copy_(conv.bias)
    pixels = torch.rand(2, 64, 64, 3)
    x = pixels.permute(0, 3, 1, 2)
    x = convs[2](torch.relu(convs[1](torch.relu(convs[0](x)))))
    expected = x.flatten(2).transpose(1, 2)
    torch.testing.assert_close(stem(pixels), expected, rtol=1e-5, atol=1e-5)
    assert merge_patches(torch.arange(16.0).reshape(1, 4, 4, 1), 2)[0, 0, 0].tolist() == [0.0, 1.0, 4.0, 5.0]


def test_grouped_tokens_equal_one_linear_per_group() -> None:
    torch.manual_seed(2)
    tokens = GroupedTokens((2, 3), d_model=4)
    x = torch.randn(3, 5)
    out = tokens(x)
    for index, (start, stop) in enumerate(((0, 2), (2, 5))):
        expected = x[:, start:stop] @ tokens.weight[start:stop] + tokens.bias[index]
        torch.testing.assert_close(out[:, index], expected)


def test_encoder_layer_equals_the_torch_layer() -> None:
    torch.manual_seed(3)
    ours = EncoderLayer(d_model=16, n_heads=4, ffn_dim=32, dropout=0.1).eval()
    reference = nn.TransformerEncoderLayer(
        16, 4, 32, dropout=0.1, activation="relu", batch_first=True, norm_first=True
    ).eval()
    with torch.no_grad():
        reference.self_attn.in_proj_weight.copy_(ours.qkv.weight)
        reference.self_attn.in_proj_bias.copy_(ours.qkv.bias)
        reference.self_attn.out_proj.weight.copy_(ours.out.weight)
        reference.self_attn.out_proj.bias.copy_(ours.out.bias)
        for mine, theirs in ((ours.ff1, reference.linear1), (ours.ff2, reference.linear2)):
            theirs.weight.copy_(mine.weight)
            theirs.bias.copy_(mine.bias)
        for mine, theirs in ((ours.norm1, reference.norm1), (ours.norm2, reference.norm2)):
            theirs.weight.copy_(mine.weight + 0.1)
            mine.weight.add_(0.1)
            theirs.bias.copy_(mine.bias)
    x = torch.randn(2, 7, 16)
    padding = torch.zeros(2, 7, dtype=torch.bool)
    padding[1, :3] = True
    # The stock layer's own path (not its fused fast path) is the reference: run it with grad enabled.
    expected = reference(x, src_key_padding_mask=padding)
    got = ours(x, padding)
    torch.testing.assert_close(got[:, 3:], expected[:, 3:], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got[0], expected[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours(x), reference(x), rtol=1e-5, atol=1e-5)


def hidden_batch(width: int = 8) -> ContextBatch:
    generator = torch.Generator().manual_seed(4)
    masks = {"text": torch.tensor([[1.0, 1.0, 0.0, 0.0]] * 2), "action": torch.tensor([[0.0, 0.0, 1.0, 1.0]] * 2)}
    return ContextBatch(
        ["x", "y"],
        torch.zeros(2, 0),
        torch.zeros(2, 5, 7),
        hidden_states=torch.randn(2, 4, width, generator=generator),
        masks=masks,
    )


def test_hidden_states_backbone_passes_through() -> None:
    backbone = HiddenStatesBackbone(hidden_dim=8)
    batch = hidden_batch()
    hidden, masks = backbone(batch)
    assert hidden is batch.hidden_states
    assert set(masks) == {"text", "action"}
    z = modality_pool(hidden, masks)
    torch.testing.assert_close(z[:, :8], batch.hidden_states[:, :2].sum(1) / (2 + 1e-4))
    assert torch.equal(z[:, 8:24], torch.zeros(2, 16))
    assert build_backbone(backbone.config()).hidden_dim == 8
    assert list(backbone.parameters()) == []


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"hidden_states": None}, "batch.hidden_states"),
        ({"hidden_states": torch.zeros(2, 4, 6)}, "width D = 8"),
        ({"hidden_states": torch.full((2, 4, 8), float("nan"))}, "finite"),
        ({"masks": None}, "batch.masks"),
        ({"masks": {"txt": torch.ones(2, 4)}}, "unknown modality"),
        ({"masks": {"text": torch.ones(2, 3)}}, r"masks\['text'\]"),
        ({"masks": {"text": torch.full((2, 4), 2.0)}}, r"\[0, 1\]"),
    ],
)
def test_hidden_states_bad_inputs_raise(change: dict, message: str) -> None:
    batch = hidden_batch()
    with pytest.raises(InputError, match=message):
        HiddenStatesBackbone(hidden_dim=8)(ContextBatch(**{**batch.__dict__, **change}))


def tiny_bert_config() -> transformers.BertConfig:
    return transformers.BertConfig(
        hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, vocab_size=500
    )


def tiny_hf(**overrides: object) -> HFBackbone:
    torch.manual_seed(5)
    return HFBackbone(tiny_bert_config(), state_dim=STATE_DIM, state_groups=STATE_GROUPS, **overrides).eval()


def test_hf_backbone_shapes_masks_and_padding() -> None:
    backbone = tiny_hf(max_text_tokens=8)
    batch = make_batch(["push the red box", "reach"])
    hidden, masks = backbone(batch)
    # T = 8 text positions + 3 state tokens + 5 actions; no image hook -> no image mask.
    assert hidden.shape == (2, 8 + 3 + 5, 32) and backbone.hidden_dim == 32
    assert set(masks) == {"text", "state", "action"}
    assert masks["text"].sum(dim=1).tolist() == [4.0, 1.0]
    assert masks["state"][:, 8:11].sum().item() == 6.0 and masks["action"][:, 11:].sum().item() == 10.0
    alone = ContextBatch(["reach"], batch.states[1:], batch.chunks[1:], batch.images[1:])
    z = modality_pool(hidden, masks)
    torch.testing.assert_close(modality_pool(*backbone(alone))[0], z[1], rtol=1e-5, atol=1e-5)


def test_hf_backbone_rebuilds_from_config_and_freezes_only_the_model() -> None:
    backbone = tiny_hf()
    config = backbone.config()
    assert config["model"]["model_type"] == "bert" and config["kind"] == "hf"
    rebuilt = build_backbone(config)
    rebuilt.load_state_dict(backbone.state_dict())
    batch = make_batch(["stack the blocks"])
    torch.testing.assert_close(rebuilt.eval()(batch)[0], backbone(batch)[0])
    backbone.freeze()
    assert not any(p.requires_grad for p in backbone.model.parameters())
    assert all(p.requires_grad for p in backbone.embed_hook.parameters())


class WordTokenizer:
    """A tiny tokenizer with the transformers call signature: one id per known word, 0 = padding."""

    name_or_path = "tiny-word-tokenizer"
    vocabulary: ClassVar[dict[str, int]] = {"push": 5, "the": 6, "box": 7}

    def __call__(self, texts: list[str], padding: str, truncation: bool, max_length: int, return_tensors: str) -> dict:
        assert padding == "max_length" and truncation and return_tensors == "pt"
        rows = [[self.vocabulary.get(word, 1) for word in text.split()][:max_length] for text in texts]
        ids = torch.tensor([row + [0] * (max_length - len(row)) for row in rows])
        return {"input_ids": ids, "attention_mask": (ids != 0).long()}


def test_hf_backbone_with_tokenizer_and_custom_hook() -> None:
    tokenizer = WordTokenizer()
    backbone = tiny_hf(tokenizer=tokenizer, max_text_tokens=4)
    _, masks = backbone(make_batch(["push the box", "push"]))
    assert masks["text"][:, :4].tolist() == [[1.0, 1.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]]
    with pytest.raises(InputError, match="tokenizer"):
        build_backbone(backbone.config())
    assert build_backbone(backbone.config(), tokenizer=tokenizer).tokenizer is tokenizer


def test_hf_backbone_bad_model_raises() -> None:
    with pytest.raises(InputError, match="HFBackbone.model"):
        HFBackbone("bert-base-uncased", state_dim=3)
    with pytest.raises(InputError, match="HFBackbone.layer"):
        HFBackbone(tiny_bert_config(), state_dim=3, layer=5)


def test_build_backbone_unknown_kind_raises() -> None:
    with pytest.raises(InputError, match="unknown kind"):
        build_backbone({"kind": "nope"})
    with pytest.raises(InputError, match="kind"):
        build_backbone({"hidden_dim": 3})
