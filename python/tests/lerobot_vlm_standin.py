"""LeRobot-shaped flow models with a VLM prefix, read at lerobot 7427f31, for the VLM-state
capture (traceflow.integrations.vlm_state); tiny and randomly initialised:

- `PI0Pytorch` / `PI0Policy` (src/lerobot/policies/pi0/modeling_pi0.py): the module tree of
  openpi_standin's PI0Pytorch (LeRobot's PaliGemmaWithExpertModel is "almost an exact copy":
  `paligemma.model.language_model` a PiGemmaModel whose norm returns (output, gate), the
  `paligemma.language_model` property), with LeRobot's `sample_actions(images, img_masks,
  lang_tokens, lang_masks, state, noise=None, num_steps=None, **kwargs)`: embed_prefix, the
  prefix pass, then this module's `euler_integrate` (imported by name, as LeRobot's modeling
  module does, so `guide_euler_integrate(this module)` patches it) around a lambda calling
  `self.denoise_step(state=, prefix_pad_masks=, past_key_values=, x_t=, timestep=)`;
  `PI0Policy.model` and `predict_action_chunk(batch, **kwargs)`.
- `VLAFlowMatching` / `SmolVLAPolicy` (src/lerobot/policies/smolvla/modeling_smolvla.py and
  smolvlm_with_expert.py): `vlm_with_expert` (SmolVLMWithExpertModel) with `.vlm.model.
  text_model` (`get_vlm_model()` = `vlm.model`) and `.lm_expert`; its forward runs the layers of
  both over `inputs_embeds = [prefix, suffix]` (None skipped) and ends with `models[i].norm(h)`
  for each non-None stream (a plain RMSNorm returning the tensor); `embed_prefix(images,
  img_masks, lang_tokens, lang_masks, state=state)` puts the state in the prefix.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

import openpi_standin as op
from lerobot_standin import euler_integrate  # noqa: F401  (the name guide_euler_integrate patches)


class PI0Pytorch(op.PI0Pytorch):
    """LeRobot's PI0Pytorch: openpi's tree, LeRobot's sample_actions."""

    @torch.no_grad()
    def sample_actions(self, images, img_masks, lang_tokens, lang_masks, state, noise=None, num_steps=None,
                       **kwargs):
        if num_steps is None:
            num_steps = 10
        bsize = state.shape[0]
        device = state.device
        if noise is None:
            noise = self.sample_noise((bsize, self.config.action_horizon, self.config.action_dim), device)
        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        prefix_att_2d_masks = op.make_att_2d_masks(prefix_pad_masks, prefix_att_masks)
        prefix_position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
        prefix_att_2d_masks_4d = self._prepare_attention_masks_4d(prefix_att_2d_masks)
        _, past_key_values = self.paligemma_with_expert.forward(
            attention_mask=prefix_att_2d_masks_4d,
            position_ids=prefix_position_ids,
            past_key_values=None,
            inputs_embeds=[prefix_embs, None],
            use_cache=True,
        )
        return euler_integrate(
            lambda input_x_t, current_timestep: self.denoise_step(
                state=state,
                prefix_pad_masks=prefix_pad_masks,
                past_key_values=past_key_values,
                x_t=input_x_t,
                timestep=current_timestep,
            ),
            noise,
            num_steps,
            rtc_processor=None,
            rtc_enabled=False,
            inference_delay=kwargs.get("inference_delay"),
            prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
            execution_horizon=kwargs.get("execution_horizon"),
        )


class PI0Policy:
    def __init__(self, config: op.Pi0Config, seed: int = 0):
        self.config = config
        self.model = PI0Pytorch(config, seed=seed)

    def predict_action_chunk(self, batch, **kwargs):
        obs = batch["observation"]
        images, img_masks, tokens, masks, state = self.model._preprocess_observation(obs, train=False)
        return self.model.sample_actions(images, img_masks, tokens, masks, state, noise=batch.get("noise"), **kwargs)


# --- SmolVLA -------------------------------------------------------------------------


class RMSNorm(nn.Module):
    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.weight = nn.Parameter(1.0 + 0.1 * torch.randn(dim))
        self.eps = eps

    def forward(self, hidden_states):
        dtype = hidden_states.dtype
        h = hidden_states.to(torch.float32)
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(dtype)


class TextModel(nn.Module):
    def __init__(self, width, depth, vocab=None):
        super().__init__()
        self.embed_tokens = nn.Embedding(vocab, width) if vocab else None
        self.layers = nn.ModuleList([op.GemmaDecoderLayer(width) for _ in range(depth)])
        self.norm = RMSNorm(width)

    def get_input_embeddings(self):
        return self.embed_tokens


class SmolVLMModel(nn.Module):
    def __init__(self, config: op.Pi0Config):
        super().__init__()
        self.vision = nn.Linear(3 * config.patch * config.patch, config.width)
        self.text_model = TextModel(config.width, config.depth, vocab=config.vocab)
        self._patch = config.patch

    def get_image_features(self, pixel_values):
        b, c, h, w = pixel_values.shape
        p = self._patch
        patches = pixel_values.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5).reshape(b, -1, c * p * p)
        return self.vision(patches)


class SmolVLMForConditionalGeneration(nn.Module):
    def __init__(self, config):
        super().__init__()
        self.model = SmolVLMModel(config)


class SmolVLMWithExpertModel(nn.Module):
    def __init__(self, config: op.Pi0Config):
        super().__init__()
        self.vlm = SmolVLMForConditionalGeneration(config)
        self.lm_expert = TextModel(config.width, config.depth)

    def get_vlm_model(self):
        return self.vlm.model

    def embed_image(self, image):
        return self.get_vlm_model().get_image_features(image)

    def embed_language_tokens(self, tokens):
        return self.get_vlm_model().text_model.get_input_embeddings()(tokens)

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None,
                use_cache=None):
        models = [self.get_vlm_model().text_model, self.lm_expert]
        fill_kv_cache = use_cache and past_key_values is None
        caches = [] if fill_kv_cache else past_key_values
        mask = torch.where(attention_mask, 0.0, -2.3819763e38)[:, None]
        for layer_idx in range(len(models[0].layers)):
            outputs = []
            for i, hidden in enumerate(inputs_embeds):
                if hidden is None:
                    outputs.append(None)
                    continue
                if i == 0:
                    h, cache = models[0].layers[layer_idx](hidden, mask, None, True)
                    if fill_kv_cache:
                        caches.append(cache)
                else:
                    k, v = past_key_values[layer_idx]
                    h, _ = models[1].layers[layer_idx](hidden, mask, (k, v), False)
                outputs.append(h)
            inputs_embeds = outputs
        outputs_embeds = []
        for i, hidden_states in enumerate(inputs_embeds):  # final norm
            outputs_embeds.append(models[i].norm(hidden_states) if hidden_states is not None else None)
        return outputs_embeds, caches


class VLAFlowMatching(nn.Module):
    def __init__(self, config: op.Pi0Config, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.config = config
        self.vlm_with_expert = SmolVLMWithExpertModel(config)
        self.state_proj = nn.Linear(config.action_dim, config.width)
        self.action_in_proj = nn.Linear(config.action_dim, config.width)
        self.action_time_mlp = nn.Linear(2 * config.width, config.width)
        self.action_out_proj = nn.Linear(config.width, config.action_dim)

    def sample_noise(self, shape, device):
        return torch.normal(mean=0.0, std=1.0, size=shape, dtype=torch.float32, device=device)

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
        embs, pad_masks = [], []
        for img, img_mask in zip(images, img_masks, strict=True):
            e = self.vlm_with_expert.embed_image(img)
            embs.append(e)
            pad_masks.append(img_mask[:, None].expand(e.shape[0], e.shape[1]))
        embs.append(self.vlm_with_expert.embed_language_tokens(lang_tokens))
        pad_masks.append(lang_masks)
        state_emb = self.state_proj(state)[:, None, :]
        embs.append(state_emb)
        pad_masks.append(torch.ones(state.shape[0], 1, dtype=torch.bool, device=state.device))
        embs = torch.cat(embs, dim=1)
        pad_masks = torch.cat(pad_masks, dim=1)
        att = [0] * (embs.shape[1] - 1) + [1]
        att_masks = torch.tensor(att, dtype=torch.bool, device=embs.device)[None].expand(embs.shape[0], -1)
        return embs, pad_masks, att_masks

    @torch.no_grad()
    def sample_actions(self, images, img_masks, lang_tokens, lang_masks, state, noise=None, **kwargs):
        bsize = state.shape[0]
        device = state.device
        if noise is None:
            noise = self.sample_noise((bsize, self.config.action_horizon, self.config.action_dim), device)
        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(
            images, img_masks, lang_tokens, lang_masks, state=state
        )
        prefix_att_2d_masks = op.make_att_2d_masks(prefix_pad_masks, prefix_att_masks)
        prefix_position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
        _, past_key_values = self.vlm_with_expert.forward(
            attention_mask=prefix_att_2d_masks,
            position_ids=prefix_position_ids,
            past_key_values=None,
            inputs_embeds=[prefix_embs, None],
            use_cache=True,
        )
        return euler_integrate(
            lambda input_x_t, current_timestep: self.denoise_step(
                x_t=input_x_t,
                prefix_pad_masks=prefix_pad_masks,
                past_key_values=past_key_values,
                timestep=current_timestep,
            ),
            noise,
            10,
            rtc_processor=None,
            rtc_enabled=False,
        )

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep):
        b, h, _ = x_t.shape
        t = timestep[:, None, None].expand(b, h, self.config.width)
        x = self.action_time_mlp(torch.cat([self.action_in_proj(x_t), torch.sin(t)], dim=-1))
        length = prefix_pad_masks.shape[1]
        mask = torch.cat([prefix_pad_masks[:, None, :].expand(b, h, length),
                          torch.ones(b, h, h, dtype=torch.bool)], dim=2)
        out, _ = self.vlm_with_expert.forward(attention_mask=mask, past_key_values=past_key_values,
                                              inputs_embeds=[None, F.silu(x)], use_cache=False)
        return self.action_out_proj(out[1])


class SmolVLAPolicy:
    def __init__(self, config: op.Pi0Config, seed: int = 0):
        self.config = config
        self.model = VLAFlowMatching(config, seed=seed)

    def predict_action_chunk(self, batch, **kwargs):
        obs = batch["observation"]
        return self.model.sample_actions(list(obs.images.values()), list(obs.image_masks.values()),
                                         obs.tokenized_prompt, obs.tokenized_prompt_mask, obs.state,
                                         noise=batch.get("noise"), **kwargs)
