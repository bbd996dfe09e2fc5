"""``load_prior(name, **options)``: the prior named on the command line, built with its options."""

from __future__ import annotations

from apap_mi.prior.base import NoPrior, Prior

PRIOR_NAMES = ("none", "sd", "tiny", "exemplar")


def load_prior(name: str, **options) -> Prior:
    """The prior called ``name``:

    - 'none': :class:`NoPrior` (L_SDS = 0); options are not used.
    - 'sd': ``StableDiffusionPrior.from_pretrained(**options)`` (model, device, dtype, object_name, prompt,
      sds, lora, ...); options given as None take their defaults. Raises ModelNotFoundError when the
      weights are missing; never falls back to another prior.
    - 'tiny': ``apap_mi.prior.tiny.TinyPrior(**options)``, the embedded pixel-space DDPM; None options
      are dropped as for 'sd'.
    - 'exemplar': ``apap_mi.prior.exemplar.ExemplarPrior.load(model or the shipped set, **options)``, the exact
      denoiser of the shipped training renders; ``model`` is another exemplar folder.
    """
    given = {k: v for k, v in options.items() if v is not None}
    if name == "none":
        return NoPrior()
    if name == "sd":
        from apap_mi.prior.sd import StableDiffusionPrior

        return StableDiffusionPrior.from_pretrained(**given)
    if name == "tiny":
        try:
            from apap_mi.prior.tiny import TinyPrior
        except ModuleNotFoundError as exc:
            if exc.name not in ("apap_mi.prior.tiny",):
                raise
            raise ImportError(
                "the embedded prior 'tiny' (apap_mi.prior.tiny) is not part of this installation yet; "
                "use --prior sd (Stable Diffusion weights needed) or --prior none"
            ) from exc
        return TinyPrior(**given)
    if name == "exemplar":
        from apap_mi.prior.exemplar import ExemplarPrior, default_exemplar_dir

        return ExemplarPrior.load(given.pop("model", None) or default_exemplar_dir(), **given)
    raise ValueError(f"unknown prior {name!r}: choose one of {PRIOR_NAMES}")
