"""Our stateless DDPM/DDIM arithmetic agrees with diffusers' schedulers."""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from sdp.diffusion import NoiseSchedule


def test_add_noise_matches_diffusers_ddpm() -> None:
    ours = NoiseSchedule(100, "squaredcos_cap_v2")
    ref = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    x0, noise = torch.randn(8, 10, 7), torch.randn(8, 10, 7)
    t = torch.randint(0, 100, (8,))
    torch.testing.assert_close(
        ours.add_noise(x0, noise, t), ref.add_noise(x0, noise, t), atol=1e-6, rtol=1e-6
    )


def test_ddim_sampling_matches_diffusers() -> None:
    ours = NoiseSchedule(100, "squaredcos_cap_v2", clip_sample=True)
    ref = DDIMScheduler(
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type="epsilon",
    )
    ref.set_timesteps(10)
    assert ours.ddim_timesteps(10) == ref.timesteps.tolist()
    torch.manual_seed(0)
    x_ours = x_ref = torch.randn(4, 10, 7)
    for t in ours.ddim_timesteps(10):
        eps = torch.sin(x_ours * 3 + t)  # any deterministic "model"
        x_ours = ours.ddim_step(eps, t, x_ours, 10)
        x_ref = ref.step(torch.sin(x_ref * 3 + t), t, x_ref).prev_sample
    torch.testing.assert_close(x_ours, x_ref, atol=1e-5, rtol=1e-5)
