"""Image priors for the SDS term of Alg. 1."""

from apap_mi.prior.base import NoPrior, Prior, SDSConfig, composite, guided_noise, sample_timestep, sds_gradient, sds_surrogate

__all__ = ["NoPrior", "Prior", "SDSConfig", "composite", "guided_noise", "sample_timestep", "sds_gradient", "sds_surrogate"]
