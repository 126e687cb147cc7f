"""A tiny randomly initialised stand-in for openpi's PyTorch pi0 (read at openpi 15a9616:
src/openpi/models_pytorch/pi0_pytorch.py, gemma_pytorch.py and transformers_replace's
modeling_gemma.py / modeling_paligemma.py), with the real module tree, attribute names,
call signatures and call order, so that traceflow.integrations meets what it meets in openpi:

- PI0Pytorch.paligemma_with_expert (PaliGemmaWithExpertModel) with .paligemma
  (PaliGemmaForConditionalGeneration: .model.language_model a GemmaModel, and the
  `language_model` property returning it) and .gemma_expert (GemmaForCausalLM: .model);
- GemmaModel.forward(inputs_embeds, attention_mask, position_ids, past_key_values, use_cache,
  adarms_cond) runs its layers, then `hidden_states, _ = self.norm(hidden_states, adarms_cond)`
  (GemmaRMSNorm returns (output, gate), computes in float32, returns the input's dtype);
- PaliGemmaWithExpertModel.forward calls `language_model.forward(...)` (prefix) or
  `gemma_expert.model.forward(...)` (suffix) explicitly, so hooks on those never fire;
- sample_actions: _preprocess_observation, embed_prefix, the prefix pass with use_cache, then
  openpi's while loop over `self.denoise_step(state, prefix_pad_masks, past_key_values, x_t,
  expanded_time)`, line for line.

The transformer itself is small and simplified (no rotary embedding, one head per layer,
a list of (k, v) per layer as the cache): what matters here is the structure, not Gemma's
numerics. `OpenpiPolicy` plays openpi's `Policy` (infer, metadata, _model,
_pytorch_device, `_sample_actions = model.sample_actions`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn


@dataclasses.dataclass
class Pi0Config:
    action_dim: int = 8
    action_horizon: int = 10
    width: int = 16              # the VLM's width (2048 for gemma_2b)
    expert_width: int = 12
    depth: int = 2
    vocab: int = 64
    image_size: int = 8
    patch: int = 4
    pi05: bool = False
    dtype: str = "float32"       # openpi's default is "bfloat16"
    pytorch_compile_mode: object = None


class GemmaRMSNorm(nn.Module):
    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.eps = eps
        self.dim = dim
        self.weight = nn.Parameter(torch.randn(dim) * 0.1)
        self.dense = None

    def forward(self, x, cond=None):
        dtype = x.dtype
        var = torch.mean(torch.square(x.float()), dim=-1, keepdim=True)
        normed = x * torch.rsqrt(var + self.eps)
        normed = normed * (1.0 + self.weight.float())
        return normed.to(dtype), None


class GemmaAttention(nn.Module):
    def __init__(self, width):
        super().__init__()
        self.q_proj = nn.Linear(width, width, bias=False)
        self.k_proj = nn.Linear(width, width, bias=False)
        self.v_proj = nn.Linear(width, width, bias=False)
        self.o_proj = nn.Linear(width, width, bias=False)
        self.scaling = width ** -0.5


class GemmaMLP(nn.Module):
    def __init__(self, width):
        super().__init__()
        self.up_proj = nn.Linear(width, 2 * width, bias=False)
        self.down_proj = nn.Linear(2 * width, width, bias=False)

    def forward(self, x):
        return self.down_proj(F.gelu(self.up_proj(x), approximate="tanh"))


class GemmaDecoderLayer(nn.Module):
    def __init__(self, width):
        super().__init__()
        self.input_layernorm = GemmaRMSNorm(width)
        self.self_attn = GemmaAttention(width)
        self.post_attention_layernorm = GemmaRMSNorm(width)
        self.mlp = GemmaMLP(width)

    def forward(self, hidden, attention_mask, cache, use_cache):
        x, _ = self.input_layernorm(hidden)
        q, k, v = self.self_attn.q_proj(x), self.self_attn.k_proj(x), self.self_attn.v_proj(x)
        new_cache = (k, v) if use_cache else None
        if cache is not None:  # the prefix's keys and values (the expert attends to them)
            k = torch.cat([cache[0].to(k.dtype), k], dim=1)
            v = torch.cat([cache[1].to(v.dtype), v], dim=1)
        scores = torch.matmul(q, k.transpose(1, 2)) * self.self_attn.scaling + attention_mask[:, 0].to(q.dtype)
        att = torch.matmul(torch.softmax(scores.float(), dim=-1).to(v.dtype), v)
        hidden = hidden + self.self_attn.o_proj(att)
        x, _ = self.post_attention_layernorm(hidden)
        return hidden + self.mlp(x), new_cache


@dataclasses.dataclass
class BaseModelOutputWithPast:
    last_hidden_state: torch.Tensor
    past_key_values: object = None


class GemmaModel(nn.Module):
    def __init__(self, width, depth, vocab=None, cache_width=None):
        super().__init__()
        self.embed_tokens = nn.Embedding(vocab, width) if vocab else None
        self.layers = nn.ModuleList([GemmaDecoderLayer(width) for _ in range(depth)])
        self.norm = GemmaRMSNorm(width)
        # the expert reads the prefix's cache through its own projection of the VLM's width
        self.cache_proj = nn.Linear(cache_width, width, bias=False) if cache_width else None

    def forward(self, inputs_embeds=None, attention_mask=None, position_ids=None, past_key_values=None,
                use_cache=None, adarms_cond=None):
        hidden_states = inputs_embeds
        if len(self.layers) > 0 and self.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
            hidden_states = hidden_states.to(torch.bfloat16)
        caches = []
        for i, decoder_layer in enumerate(self.layers):
            cache = None
            if past_key_values is not None:
                k, v = past_key_values[i]
                proj = self.cache_proj.weight.dtype
                cache = (self.cache_proj(k.to(proj)), self.cache_proj(v.to(proj)))
            hidden_states, new_cache = decoder_layer(hidden_states, attention_mask, cache, use_cache)
            caches.append(new_cache)
        hidden_states, _ = self.norm(hidden_states, adarms_cond)
        return BaseModelOutputWithPast(last_hidden_state=hidden_states, past_key_values=caches if use_cache else None)


class PaliGemmaModel(nn.Module):
    def __init__(self, config: Pi0Config):
        super().__init__()
        patch_dim = 3 * config.patch * config.patch
        self.vision_tower = nn.Linear(patch_dim, config.width)
        self.multi_modal_projector = nn.Linear(config.width, config.width)
        self.language_model = GemmaModel(config.width, config.depth, vocab=config.vocab)
        self._patch = config.patch

    def get_image_features(self, pixel_values):
        b, c, h, w = pixel_values.shape
        p = self._patch
        patches = pixel_values.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5).reshape(b, -1, c * p * p)
        proj = self.multi_modal_projector.weight.dtype
        return self.multi_modal_projector(self.vision_tower(patches.to(proj)))


class PaliGemmaForConditionalGeneration(nn.Module):
    def __init__(self, config: Pi0Config):
        super().__init__()
        self.model = PaliGemmaModel(config)

    @property
    def language_model(self):  # "Make modules available throught conditional class for BC"
        return self.model.language_model


class GemmaForCausalLM(nn.Module):
    def __init__(self, config: Pi0Config):
        super().__init__()
        self.model = GemmaModel(config.expert_width, config.depth, cache_width=config.width)


class PaliGemmaWithExpertModel(nn.Module):
    def __init__(self, config: Pi0Config, precision="bfloat16"):
        super().__init__()
        self.paligemma = PaliGemmaForConditionalGeneration(config)
        self.gemma_expert = GemmaForCausalLM(config)
        self.gemma_expert.model.embed_tokens = None
        if precision == "bfloat16":
            self.to(dtype=torch.bfloat16)
            for name, param in self.named_parameters():  # openpi keeps these float32
                if any(s in name for s in ("input_layernorm", "post_attention_layernorm", "model.norm")):
                    param.data = param.data.to(dtype=torch.float32)

    def embed_image(self, image):
        return self.paligemma.model.get_image_features(image)

    def embed_language_tokens(self, tokens):
        return self.paligemma.language_model.embed_tokens(tokens)

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None,
                use_cache=None, adarms_cond=None):
        if adarms_cond is None:
            adarms_cond = [None, None]
        if inputs_embeds[1] is None:
            prefix_output = self.paligemma.language_model.forward(
                inputs_embeds=inputs_embeds[0], attention_mask=attention_mask, position_ids=position_ids,
                past_key_values=past_key_values, use_cache=use_cache, adarms_cond=adarms_cond[0])
            return [prefix_output.last_hidden_state, None], prefix_output.past_key_values
        suffix_output = self.gemma_expert.model.forward(
            inputs_embeds=inputs_embeds[1], attention_mask=attention_mask, position_ids=position_ids,
            past_key_values=past_key_values, use_cache=use_cache, adarms_cond=adarms_cond[1])
        return [None, suffix_output.last_hidden_state], None


def make_att_2d_masks(pad_masks, att_masks):
    cumsum = torch.cumsum(att_masks, dim=1)
    att_2d_masks = cumsum[:, None, :] <= cumsum[:, :, None]
    pad_2d_masks = pad_masks[:, None, :] * pad_masks[:, :, None]
    return att_2d_masks & pad_2d_masks


@dataclasses.dataclass
class Observation:
    images: dict
    image_masks: dict
    state: torch.Tensor
    tokenized_prompt: torch.Tensor
    tokenized_prompt_mask: torch.Tensor


class PI0Pytorch(nn.Module):
    def __init__(self, config: Pi0Config, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.config = config
        self.pi05 = config.pi05
        self.paligemma_with_expert = PaliGemmaWithExpertModel(config, precision=config.dtype)
        w = config.expert_width
        self.action_in_proj = nn.Linear(config.action_dim, w)
        self.action_out_proj = nn.Linear(w, config.action_dim)
        if self.pi05:
            self.state_prefix_proj = nn.Linear(config.action_dim, config.width)
            self.time_mlp_in = nn.Linear(w, w)
            self.time_mlp_out = nn.Linear(w, w)
        else:
            self.state_proj = nn.Linear(config.action_dim, w)
            self.action_time_mlp_in = nn.Linear(2 * w, w)
            self.action_time_mlp_out = nn.Linear(w, w)

    def _prepare_attention_masks_4d(self, att_2d_masks):
        return torch.where(att_2d_masks[:, None, :, :], 0.0, -2.3819763e38)

    def _preprocess_observation(self, observation, *, train=True):
        return (list(observation.images.values()), list(observation.image_masks.values()),
                observation.tokenized_prompt, observation.tokenized_prompt_mask, observation.state)

    def sample_noise(self, shape, device):
        return torch.normal(mean=0.0, std=1.0, size=shape, dtype=torch.float32, device=device)

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks):
        embs, pad_masks, att_masks = [], [], []
        for img, img_mask in zip(images, img_masks, strict=True):
            img_emb = self.paligemma_with_expert.embed_image(img)
            bsize, num_img_embs = img_emb.shape[:2]
            embs.append(img_emb)
            pad_masks.append(img_mask[:, None].expand(bsize, num_img_embs))
            att_masks += [0] * num_img_embs
        lang_emb = self.paligemma_with_expert.embed_language_tokens(lang_tokens)
        lang_emb = lang_emb * math.sqrt(lang_emb.shape[-1])
        embs.append(lang_emb)
        pad_masks.append(lang_masks)
        att_masks += [0] * lang_emb.shape[1]
        embs = torch.cat(embs, dim=1)
        pad_masks = torch.cat(pad_masks, dim=1)
        att_masks = torch.tensor(att_masks, dtype=torch.bool, device=pad_masks.device)
        att_masks = att_masks[None, :].expand(pad_masks.shape[0], len(att_masks))
        return embs, pad_masks, att_masks

    def embed_suffix(self, state, noisy_actions, timestep):
        w = self.config.expert_width
        half = torch.arange(w // 2, dtype=torch.float32, device=timestep.device)
        freq = torch.exp(-math.log(100.0) * half / max(1, w // 2 - 1))
        time_emb = torch.cat([torch.sin(timestep[:, None] * freq), torch.cos(timestep[:, None] * freq)], dim=-1)
        action_emb = self.action_in_proj(noisy_actions)
        embs = []
        if not self.pi05:
            embs.append(self.state_proj(state.to(torch.float32))[:, None, :])
            x = torch.cat([action_emb, time_emb[:, None, :].expand_as(action_emb)], dim=2)
            embs.append(self.action_time_mlp_out(F.silu(self.action_time_mlp_in(x))))
        else:
            t = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_emb))))
            embs.append(action_emb + t[:, None, :])
        embs = torch.cat(embs, dim=1)
        bsize, length = embs.shape[:2]
        pad_masks = torch.ones(bsize, length, dtype=torch.bool, device=embs.device)
        att = ([1] if not self.pi05 else []) + [1] + [0] * (self.config.action_horizon - 1)
        att_masks = torch.tensor(att, dtype=embs.dtype, device=embs.device)[None, :].expand(bsize, length)
        return embs, pad_masks, att_masks, None

    @torch.no_grad()
    def sample_actions(self, device, observation, noise=None, num_steps=10):
        bsize = observation.state.shape[0]
        if noise is None:
            actions_shape = (bsize, self.config.action_horizon, self.config.action_dim)
            noise = self.sample_noise(actions_shape, device)

        images, img_masks, lang_tokens, lang_masks, state = self._preprocess_observation(observation, train=False)

        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        prefix_att_2d_masks = make_att_2d_masks(prefix_pad_masks, prefix_att_masks)
        prefix_position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1

        prefix_att_2d_masks_4d = self._prepare_attention_masks_4d(prefix_att_2d_masks)

        _, past_key_values = self.paligemma_with_expert.forward(
            attention_mask=prefix_att_2d_masks_4d,
            position_ids=prefix_position_ids,
            past_key_values=None,
            inputs_embeds=[prefix_embs, None],
            use_cache=True,
        )

        dt = -1.0 / num_steps
        dt = torch.tensor(dt, dtype=torch.float32, device=device)

        x_t = noise
        time = torch.tensor(1.0, dtype=torch.float32, device=device)
        while time >= -dt / 2:
            expanded_time = time.expand(bsize)
            v_t = self.denoise_step(
                state,
                prefix_pad_masks,
                past_key_values,
                x_t,
                expanded_time,
            )
            x_t = x_t + dt * v_t
            time += dt
        return x_t

    def denoise_step(self, state, prefix_pad_masks, past_key_values, x_t, timestep):
        suffix_embs, suffix_pad_masks, suffix_att_masks, adarms_cond = self.embed_suffix(state, x_t, timestep)
        suffix_len = suffix_pad_masks.shape[1]
        batch_size = prefix_pad_masks.shape[0]
        prefix_len = prefix_pad_masks.shape[1]
        prefix_pad_2d_masks = prefix_pad_masks[:, None, :].expand(batch_size, suffix_len, prefix_len)
        suffix_att_2d_masks = make_att_2d_masks(suffix_pad_masks, suffix_att_masks)
        full_att_2d_masks = torch.cat([prefix_pad_2d_masks, suffix_att_2d_masks], dim=2)
        prefix_offsets = torch.sum(prefix_pad_masks, dim=-1)[:, None]
        position_ids = prefix_offsets + torch.cumsum(suffix_pad_masks, dim=1) - 1
        full_att_2d_masks_4d = self._prepare_attention_masks_4d(full_att_2d_masks)
        outputs_embeds, _ = self.paligemma_with_expert.forward(
            attention_mask=full_att_2d_masks_4d,
            position_ids=position_ids,
            past_key_values=past_key_values,
            inputs_embeds=[None, suffix_embs.to(self.action_out_proj.weight.dtype)],
            use_cache=False,
            adarms_cond=[None, adarms_cond],
        )
        suffix_out = outputs_embeds[1]
        suffix_out = suffix_out[:, -self.config.action_horizon:]
        suffix_out = suffix_out.to(dtype=torch.float32)
        return self.action_out_proj(suffix_out)


def make_observation(config: Pi0Config, states, prompt_lengths, *, images=2, image_present=None, seed=0,
                     prompt_len=6, device="cpu"):
    """A batch of B observations: `images` cameras (`image_present[b][c]` False: that camera
    is absent, its mask off), prompts of `prompt_lengths[b]` valid tokens padded to
    `prompt_len` (mask off), the state B × action_dim."""
    states = torch.as_tensor(np.asarray(states, np.float32), device=device)
    b = states.shape[0]
    g = torch.Generator().manual_seed(seed)
    imgs, masks = {}, {}
    for c in range(images):
        pix = torch.rand(b, 3, config.image_size, config.image_size, generator=g) * 2 - 1
        # the observation's state shows in the picture, so the prefix depends on it
        pix = pix * 0.2 + states[:, :1, None, None].cpu() * (c + 1) * 0.5
        imgs[f"cam{c}"] = pix.to(device)
        present = [True] * b if image_present is None else [bool(p[c]) for p in image_present]
        masks[f"cam{c}"] = torch.tensor(present, device=device)
    tokens = torch.randint(0, config.vocab, (b, prompt_len), generator=g).to(device)
    mask = torch.arange(prompt_len)[None, :] < torch.as_tensor(prompt_lengths)[:, None]
    tokens = torch.where(mask.to(device), tokens, torch.zeros_like(tokens))
    return Observation(images=imgs, image_masks=masks, state=states, tokenized_prompt=tokens,
                       tokenized_prompt_mask=mask.to(device))


class CompositeTransform:
    """openpi's transforms.CompositeTransform: `transforms`, applied in order."""

    def __init__(self, transforms):
        self.transforms = list(transforms)

    def __call__(self, data):
        for t in self.transforms:
            data = t(data)
        return data


class OpenpiPolicy:
    """openpi's Policy around the stand-in: infer(obs, *, noise) -> {"actions": H × robot_dim}
    (identity normalization: the model's normalized coordinates are robot units here).

    With `family` ("aloha", "droid_joint", "libero") and `norm_stats` ({"state", "actions"}
    NormStats of openpi_transforms_reference), the policy keeps openpi's own transform chain
    for that stock config (`_input_transform`, `_output_transform`, made of the transcribed
    transforms, as create_trained_policy composes them): the model sees the normalized padded
    state, and the sampled chunk goes out through Unnormalize, AbsoluteActions and the
    family's Outputs, so `actions` are absolute robot units as openpi sends them."""

    def __init__(self, model: PI0Pytorch, robot_dim: int, device="cpu", num_steps: int = 10, family=None,
                 norm_stats=None, use_quantiles=False):
        self._family, self._norm_stats, self._use_quantiles = family, norm_stats, use_quantiles
        if family is not None:
            import openpi_transforms_reference as ref

            inputs, outputs = ref.data_transforms(family)
            self._input_transform = CompositeTransform(
                [*inputs, ref.Normalize(norm_stats, use_quantiles), ref.PadStatesAndActions(model.config.action_dim)])
            self._output_transform = CompositeTransform([ref.Unnormalize(norm_stats, use_quantiles), *outputs])
        self._model = model
        self._sample_actions = model.sample_actions
        self._pytorch_device = str(device)
        self._robot_dim = robot_dim
        self._num_steps = num_steps
        self._calls = 0

    @property
    def metadata(self):
        return {"policy": "openpi_standin"}

    def infer(self, obs, *, noise=None):
        state = np.zeros(self._model.config.action_dim, np.float32)
        if self._family is not None:
            import openpi_transforms_reference as ref

            keys = {k: v for k, v in obs.items() if k.startswith("observation/") or k == "state"}
            inputs = self._input_transform({k: np.array(v, np.float64) for k, v in keys.items()})
            given = np.asarray(inputs["state"], np.float32)
        else:
            given = np.asarray(obs["observation/state"], np.float32).reshape(-1)
        state[: min(len(given), len(state))] = given[: len(state)]
        observation = make_observation(self._model.config, state[None], [4], seed=self._calls,
                                       device=self._pytorch_device)
        self.last_observation = observation
        self._calls += 1
        if noise is None:
            g = torch.Generator().manual_seed(1000 + self._calls)
            noise = torch.randn(1, self._model.config.action_horizon, self._model.config.action_dim, generator=g)
        noise = torch.as_tensor(np.asarray(noise, np.float32)).reshape(1, self._model.config.action_horizon, -1)
        actions = self._sample_actions(torch.device(self._pytorch_device), observation, noise=noise,
                                       num_steps=self._num_steps)
        if self._family is not None:
            # Policy.infer: {"state": inputs["state"], "actions": ...} through the output transforms.
            out = self._output_transform({"state": np.asarray(inputs["state"], np.float64),
                                          "actions": actions[0].float().cpu().numpy().astype(np.float64)})
            return {"actions": np.asarray(out["actions"], np.float32), "policy_timing": {}}
        return {"actions": actions[0, :, : self._robot_dim].float().cpu().numpy(), "policy_timing": {}}
