"""Update rules of Alg. 1's stages on J: Adam (the paper's) and Large Steps' uniform Adam.

Adam divides each entry's first moment by the root of that entry's own second moment,

    J <- J - lr m_hat / (sqrt(v_hat) + eps),

so every entry moves by about lr per iteration wherever its gradient points consistently, however small
that gradient is. Where L_h is flat the SecondStage's gradient is SDS noise alone, and Adam turns it
into steps of full size: the waviness of thin parts. Nicolet et al. (2021, "Large Steps in Inverse
Rendering of Geometry", Sec. 5) replace the per-entry normaliser by one scalar for the whole parameter,
the largest entry of sqrt(v_hat):

    J <- J - lr m_hat / (max_k sqrt(v_hat_k) + eps),

so the update keeps the direction (and the spatial smoothness) of the moving average of the gradient,
and the entry that is pushed hardest moves by about lr. An entry whose gradient is a tenth of the
largest then moves a tenth as far, where Adam would move it as far.
"""

from __future__ import annotations

import torch

from apap_mi.options import OPTIMIZERS


class UniformAdam(torch.optim.Optimizer):
    """Adam with one step normaliser per parameter tensor: max_k sqrt(v_hat_k) (Nicolet et al. 2021).

    The moments are Adam's (betas, bias correction); only the division differs. The state (``step``,
    ``exp_avg``, ``exp_avg_sq`` per parameter) goes through ``state_dict`` like Adam's, so a checkpointed
    run resumes to the same steps.
    """

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if not lr > 0:
            raise ValueError(f"lr must be positive, got {lr}")
        if not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"betas must lie in [0, 1), got {betas}")
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float64)
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros_like(p)
                state["step"] += 1
                k = float(state["step"])
                m, v = state["exp_avg"], state["exp_avg_sq"]
                m.mul_(beta1).add_(p.grad, alpha=1.0 - beta1)
                v.mul_(beta2).addcmul_(p.grad, p.grad, value=1.0 - beta2)
                m_hat = m / (1.0 - beta1 ** k)
                scale = (v.max() / (1.0 - beta2 ** k)).sqrt() + group["eps"]
                p.sub_(m_hat / scale, alpha=group["lr"])
        return loss


def make_optimizer(name: str, params: list[torch.Tensor], lr: float) -> torch.optim.Optimizer:
    """The update rule ``name`` (one of :data:`OPTIMIZERS`) on ``params`` with learning rate ``lr``."""
    if name == "adam":
        # fused: one kernel per step instead of a dozen passes over J (the same update to float rounding)
        fused = all(p.device.type in ("cpu", "cuda") for p in params)
        return torch.optim.Adam(params, lr=lr, fused=fused)
    if name == "uniform_adam":
        return UniformAdam(params, lr=lr)
    raise ValueError(f"unknown optimizer {name!r}; choose one of {', '.join(OPTIMIZERS)}")
