"""A ceiling for the SecondStage: a "prior" that knows the answer of an APAP-Synth edit.

:class:`IntendedImagePrior` stands where the embedded prior stands in Alg. 1 and scores each render by
how far it is from a render of the intended shape build(θ') from the same view over the same background,
at the same working size: its gradient is x_0 - x_0^intended, in the model space ([-1, 1]) of the prior it
stands for, clamped as SDS. It is not a method (a user has no build(θ')): it measures what the SecondStage
(renders, resize, Poisson solve, update rule, schedule) could reach if its prior's images were exactly right,
so that a loss to L_h alone on an edit can be told apart into "the prior's images are not good enough" and
"the machinery cannot get there from the renders it sees".

The intended shape is in the source's frame (``common.Instance.target``), so a renderer of it with the
SecondStage's settings draws it where the deformed source would be.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F_nn

from apap_mi.prior.base import Prior, SDSConfig, sds_surrogate


class IntendedImagePrior(Prior):
    """L_SDS with the gradient x_0 - x_0^intended (clamped to +-``sds.grad_clip``), x_0 the render at
    ``image_size`` in [-1, 1]; the background of each render is read from its corner pixel (the objects of
    APAP-Synth's side views never reach it) and composited behind the intended shape's render over black."""

    name = "intended"

    def __init__(self, target_renderer, image_size: int = 48, device: str = "cpu") -> None:
        self.sds = SDSConfig()
        self.image_size = int(image_size)
        self.device = torch.device(device)
        self._renderer = target_renderer
        self._target_images: tuple[torch.Tensor, torch.Tensor] | None = None  # (rgb over black, mask), once rendered

    def _target(self, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        if self._target_images is None:
            V = torch.as_tensor(self._renderer.mesh.V, dtype=torch.float32)
            with torch.no_grad():
                rgb, mask = self._renderer(V, view=0, seed=0, background=None, need_mask=True)
            self._target_images = (rgb.permute(2, 0, 1)[None].to(self.device), mask[None, None].to(self.device))
        rgb, mask = self._target_images
        if rgb.shape[-2:] != size:
            raise ValueError(f"the intended shape was rendered at {tuple(rgb.shape[-2:])}, the run renders at {size}")
        return rgb, mask

    def sds_loss(self, images: torch.Tensor, generator: torch.Generator | None = None,
                 progress: float = 0.0, reference: torch.Tensor | None = None) -> torch.Tensor:
        if images.shape[0] != 1 or self._renderer.num_views != 1:
            raise ValueError("IntendedImagePrior scores one render of a one-view rig (the 2D rig) at a time")
        rgb, mask = self._target(tuple(images.shape[-2:]))
        background = images[0, :, 0, 0].detach().view(1, 3, 1, 1)
        target = rgb + (1.0 - mask) * background
        size = (self.image_size, self.image_size)

        def model_space(x: torch.Tensor) -> torch.Tensor:
            return F_nn.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False) * 2.0 - 1.0

        x0 = model_space(images.to(self.device, torch.float32))
        with torch.no_grad():
            grad = (x0 - model_space(target)).clamp(-self.sds.grad_clip, self.sds.grad_clip)
        return sds_surrogate(x0, grad)
