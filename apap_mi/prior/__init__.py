"""Image priors for the SDS term of Alg. 1.

Names are imported on first use (PEP 562), so ``import apap_mi.prior.tiny_config`` and the command
line's help do not load torch and diffusers.
"""

from importlib import import_module

_WHERE = {
    "NoPrior": "base", "Prior": "base", "SDSConfig": "base", "composite": "base", "guided_noise": "base",
    "sample_timestep": "base", "sds_gradient": "base", "dds_gradient": "base", "sds_surrogate": "base",
    "PRIOR_NAMES": "factory", "load_prior": "factory",
    "AdapterError": "adapters", "find_adapter": "adapters", "LoRAMetadata": "adapters", "LoRATrainConfig": "lora",
    "ModelNotFoundError": "sd", "StableDiffusionPrior": "sd",
}

__all__ = list(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f"apap_mi.prior.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'apap_mi.prior' has no attribute {name!r}")
