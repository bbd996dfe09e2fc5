"""Image priors for the SDS term of Alg. 1."""

from apap_mi.prior.base import NoPrior, Prior, SDSConfig, composite, guided_noise, sample_timestep, sds_gradient, sds_surrogate
from apap_mi.prior.factory import PRIOR_NAMES, load_prior
from apap_mi.prior.lora import LoRAMetadata, LoRATrainConfig
from apap_mi.prior.sd import ModelNotFoundError, StableDiffusionPrior

__all__ = ["NoPrior", "Prior", "SDSConfig", "composite", "guided_noise", "sample_timestep", "sds_gradient", "sds_surrogate",
           "PRIOR_NAMES", "load_prior", "LoRAMetadata", "LoRATrainConfig", "ModelNotFoundError", "StableDiffusionPrior"]
