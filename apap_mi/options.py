"""Names of the choices Alg. 1 offers (kept free of heavy imports so the command line starts fast)."""

PRIORS = ("tiny", "exemplar", "sd", "none")
"""Image priors: the embedded DDPM, the embedded exemplar prior (the exact denoiser of its training renders,
``apap_mi.prior.exemplar``), Stable Diffusion 2.1-base + LoRA, or none (L_h only)."""
DEFAULT_PRIOR = "exemplar"
"""The prior a run gets when none is named (``DeformConfig.prior``, ``apap-mi demo``)."""
EMBEDDED_PRIORS = ("tiny", "exemplar")
"""The priors shipped in the package, which know the APAP-Synth categories by name."""
INITS = ("lh", "arap", "poisson", "transforms", "transforms_poisson")
"""FirstStage variants of Table 1 (optimise L_h, the ARAP result, a Poisson solve with hard handles), and
the same two from the Jacobians turned by the handles' rotations (supplementary, complex 3D deformations)."""
TURNING_INITS = ("transforms", "transforms_poisson")
"""The inits that turn J_0 by the edit's handle rotations before anything else."""
STAGES = ("both", "first", "second")
"""Which stages of Alg. 1 run: both, FirstStage only (L_h only), SecondStage only."""
LOOKS = ("unlit", "shaded")
"""Looks of the differentiable renders: texture/vertex colour only (the paper's), or diffuse shading."""
OPTIMIZERS = ("adam", "uniform_adam")
"""Update rules of the SecondStage on J (``apap_mi.optim``): Adam (the paper's), or Adam with one step
normaliser for all of J (Large Steps, Nicolet et al. 2021), which moves weakly pushed faces less."""
SDS_FRAMES = ("source", "shape")
"""How each SecondStage render the prior scores is framed: by the fixed cameras around the source's unit box (the
paper's), or around the deformed shape's own unit box at that iteration, as the embedded priors' training renders
are (each sample in its own box; ``apap_mi.deform.framed``)."""
SDS_VARIANTS = ("sds", "dds")
"""Score distillation of the SecondStage: the paper's SDS, or the delta denoising score (Hertz et al. 2023)
against the source's renders (``apap_mi.prior.base.dds_gradient``)."""
