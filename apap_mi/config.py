"""The typed configuration of Alg. 1 (:class:`DeformConfig`); imports neither torch nor numpy, so the
command line builds its flags from it and checks every setting before it loads anything heavy."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from apap_mi.errors import ConfigError
from apap_mi.options import DEFAULT_PRIOR, INITS, LOOKS, OPTIMIZERS, PRIORS, SDS_FRAMES, SDS_VARIANTS, STAGES
from apap_mi.presets import FIELDS as PRESET_FIELDS
from apap_mi.presets import LORA_BACKGROUNDS, LORA_SCOPES, PRESET_NAMES, RIGS, default_preset, names_for, preset

if TYPE_CHECKING:  # only for annotations: `apap-mi CMD --help` builds its flags from this module, without numpy
    from apap_mi.edit import Edit
    from apap_mi.geometry.mesh import Mesh


CHOICES = {"prior": PRIORS, "preset": PRESET_NAMES, "init": INITS, "stages": STAGES, "look": LOOKS,
           "dim": ("auto", "2d", "3d"), "rig": RIGS, "lora_background": LORA_BACKGROUNDS, "lora_scope": LORA_SCOPES,
           "optimizer_second": OPTIMIZERS,
           "sds_variant": SDS_VARIANTS, "sds_frame": SDS_FRAMES}
"""The fields that take one of a fixed set of names (checked by ``validate``, offered by the CLI); a field
whose default is None may also be None (filled by ``resolved``)."""


def flag_name(name: str) -> str:
    """A config field as its command-line flag (``iters_first`` -> ``--iters-first``)."""
    return "--" + name.replace("_", "-")


def field_kind(f: dataclasses.Field) -> str:
    """The value type of a config field without its ``None``: 'bool', 'int', 'float' or 'str'."""
    return str(f.type).replace(" | None", "").replace("None | ", "")


@dataclass
class DeformConfig:
    """Settings of Alg. 1. Defaults are the paper's (supplementary Sec. B) unless stated; a field that is
    None by default and "from the preset" is filled by :meth:`resolved` from :mod:`apap_mi.presets`."""

    prior: str = DEFAULT_PRIOR
    """Image prior for L_SDS: 'tiny' (embedded DDPM shipped with the package), 'exemplar' (the embedded exemplar
    prior: the exact denoiser of the renders shipped with the package, ``apap_mi.prior.exemplar``), 'sd' (Stable
    Diffusion 2.1-base + LoRA, the paper's) or 'none' (L_h only: the SecondStage is skipped); the default is
    ``apap_mi.options.DEFAULT_PRIOR``."""
    preset: str | None = None
    """Named set of defaults (apap_mi.presets) that fills every field left None: 'paper' (the
    supplementary's settings), 'official-code' (what the released APAP code runs, where it differs
    from the paper: schedule, region growth, z in 2D, camera rig, LoRA backgrounds, supersampling) or
    'embedded' (the embedded prior's own SecondStage, its default); None -> the prior's default preset
    (apap_mi.presets.DEFAULT_PRESET: 'paper' for sd, 'embedded' for tiny)."""
    dim: str = "auto"
    """'2d' (a planar mesh: the preset's 2D row, with one front view in the paper's), '3d' (its 3D row,
    four canonical views) or 'auto' (planar mesh -> 2d); the cameras themselves are ``rig``'s."""
    iters_first: int | None = None
    """M: FirstStage iterations of L_h; None -> from the preset."""
    iters_second: int | None = None
    """N: SecondStage iterations of L_h + L_SDS; None -> from the preset."""
    lr: float = 1e-3
    """Adam learning rate on J in both stages (the paper's), unless ``lr_second`` is set."""
    lr_second: float | None = None
    """Adam learning rate of the SecondStage; None -> from the preset (None there: ``lr``). Adam normalises each entry's step (at
    most about lr per iteration), so where L_h is flat the SDS gradient moves J by up to this much
    per iteration whatever w_sds is; w_sds only reweighs L_SDS where L_h also pulls."""
    optimizer_second: str | None = None
    """Update rule of the SecondStage on J: 'adam' (the paper's: each entry of J normalised by its own
    gradient history, so every face moves by up to about lr_second per iteration) or 'uniform_adam'
    (Large Steps, Nicolet et al. 2021: one normaliser for all of J, the largest; a face pushed a tenth
    as hard moves a tenth as far, so SDS noise where L_h is flat moves J little; ``apap_mi.optim``);
    None -> from the preset."""
    look: str = "unlit"
    """Look of the renders the prior sees: 'unlit' (the paper's: the texture or vertex colours, no
    shading) or 'shaded' (diffuse, a key light and a dim environment). Unlit, a 3D mesh with neither
    texture nor vertex colours is a flat grey silhouette, so the prior sees nothing of its shape
    inside the outline; 'shaded' shows it. The pictures (summary.png, optim.gif) use this look too,
    except for such plain 3D meshes, which they always show shaded (``outputs.picture_look``)."""
    sds_t_max: float | None = None
    """Upper end of the SDS timestep range t ~ U[t_min, t_max] (fractions of the training steps);
    None -> from the preset (None there: the prior's own, 0.98, the paper's, for both shipped priors). Lower values keep the
    prior on fine detail: at high t it only sees a blurred silhouette of the render."""
    sds_t_max_end: float | None = None
    """A decreasing timestep schedule: the upper end of the SDS timestep range falls linearly from
    ``sds_t_max`` at the SecondStage's first iteration to this value at its last (DreamTime, Huang et
    al. 2023: the prior settles coarse structure first and detail last); 0 -> no schedule (the
    paper's uniform t); None -> from the preset."""
    sds_guidance_scale: float | None = None
    """s of the classifier-free guidance in the SDS step, in the official form eps_c + s (eps_c - eps_u);
    None -> the prior's own (100 for Stable Diffusion, the paper's; 3 for the embedded prior,
    ``TinySDSConfig``). 0: the class- or text-conditional prediction alone."""
    sds_draws: int | None = None
    """(t, eps) draws averaged per SDS gradient; None -> from the preset (1, the paper's, unless the
    prior's preset says otherwise). K draws have 1/K of one draw's variance; the embedded prior
    evaluates them in one batched call."""
    sds_denoise_steps: int | None = None
    """k: the SDS (or DDS) gradient scores the render against the prior's k-step deterministic DDIM denoising
    of x_t instead of its one-step prediction: w(t) sqrt(a_t / (1 - a_t)) (x_0 - x0_hat_k), which for k = 1 is
    Eqn. 6 exactly (``apap_mi.prior.base.implied_noise``). A larger k gives a cleaner image of what the prior
    would make of the render (as SDEdit's targets), at k denoiser calls per iteration; the embedded prior
    only. None -> from the preset (1, the paper's)."""
    sds_variant: str | None = None
    """Score distillation of the SecondStage: 'sds' (the paper's, Eqn. 6: w(t) (eps_hat(x_t) - eps)) or 'dds'
    (the delta denoising score, Hertz et al. 2023: the source mesh is rendered from the same view over the
    same background and noised with the same (t, eps), and the gradient is w(t) (eps_hat(x_t) -
    eps_hat(x_t^src))). With 'dds' the source is a fixed point: the prior's pull on the source itself
    (towards its family's mean) cancels, as does eps, so what is left asks only that the change from the
    source be one the prior finds likely (``apap_mi.prior.base.dds_gradient``); it costs a second render
    (without gradients) and twice the denoiser's batch. None -> from the preset."""
    sds_frame: str | None = None
    """How the renders the prior scores are framed: 'source' (the paper's: the rig's cameras around the source's
    unit box, so a shape an edit makes taller is seen taller) or 'shape' (each render around the deformed shape's
    own unit box at that iteration, centre and scale held constant in the gradient: the prior judges its
    proportions, as its training renders showed each sample in its own box; the handles still set its size).
    None -> from the preset."""
    smooth_length: float | None = None
    """Smoothing length (normalised units) of the Large Steps preconditioner (Nicolet et al. 2021)
    applied to the SecondStage gradient of J on the face graph, (I + lambda L_F)^-1 with
    lambda = (length / h)^2 (``apap_mi.geometry.smoothing``); 0 -> off (the paper's plain Adam);
    None -> from the preset. Damps the SDS noise that Adam would otherwise turn into waviness."""
    min_prior_gap: float | None = None
    """Gate of the SecondStage: it runs only where the prior finds the FirstStage (L_h) result at least
    this much less plausible than the source, as the relative gap of their denoising errors
    (``Prior.denoising_error`` of renders from every view of the rig; ``apap_mi.trust.prior_gate``).
    Where L_h alone already gives a shape the prior finds as plausible as the source, SDS has nothing
    to correct and would only add noise, so the result is the L_h one (with a warning). It acts where
    the prior knows the object (``Prior.knows_object``); 0 -> always run (the paper); None -> from
    the preset."""
    trust_iou: float | None = None
    """Trust region of the SecondStage (``apap_mi.trust``) for objects the prior does not know (the
    embedded prior: an object name that matches none of its categories): the prior's change of J is
    scaled back until the result's silhouettes overlap those of the FirstStage (L_h-only) result with
    at least this mean IoU, so it cannot erase the parts of a shape it has no model of; 0 -> off (the
    paper); None -> from the preset."""
    skip_unknown: bool | None = None
    """Skip the SecondStage, with a warning, for an object the prior has no model of (the embedded prior:
    a name that matches none of its categories), so the result is the L_h one; None -> from the preset
    (the embedded prior's: skip; the paper's: run it)."""
    skip_second_stage: bool | None = None
    """Skip the SecondStage on every object, with a warning, so the result is the L_h one: the preset's
    prior did not improve on L_h alone on its validation edits in this dimension (the embedded prior in
    3D); None -> from the preset; False runs it."""
    w_h: float = 1.0
    """Weight of the handle loss L_h."""
    w_sds: float | None = None
    """Weight of L_SDS; 0 -> the SecondStage renders nothing (its other terms alone); None -> from the preset."""
    w_contact: float | None = None
    """Weight of the ground-contact term L_c of the SecondStage: where an anchor rests on the ground (the lowest
    vertices along +y), the source's other vertices on the ground keep their height, so that an edit that lifts
    one part does not lift the feet it leaves free (``apap_mi.geometry.contact``); 0 -> off (the paper);
    None -> from the preset."""
    w_symmetry: float | None = None
    """Weight of L_sym, the SecondStage's term that keeps the source's mirror planes (x or z through its box's
    centre, where the mirrored source lies on itself): dragging one corner of a symmetric object moves its mirror
    image alike (``apap_mi.geometry.symmetry``); 0 -> off (the paper); None -> from the preset."""
    symmetry_tolerance: float = 1.5
    """How close the mirrored source must lie to itself for a plane to count: the 99th percentile of its vertices'
    distances to the nearest vertex, in mean edge lengths (a remeshed symmetric shape: about 0.6)."""
    contact_tolerance: float = 0.01
    """Height above the lowest vertex, as a fraction of the mesh's height, within which a vertex touches the
    ground (the ground-contact term's set)."""
    anchor_weight: float = 1.0
    """lambda of Eqn. 3 (the official code's constraint weight)."""
    region_radius: float | None = None
    """r of region handles/anchors in normalised units; 0 turns growth off (exactly the listed vertices);
    None -> the edit's (an edit JSON's region_radius, 0.01 by default; 0 for keypoint files that
    already list regions, see apap_mi.edit.read_keypoints)."""
    region_handles: bool | None = None
    """Grow handles into regions of radius r; None -> from the preset (the paper: in 2D, not in 3D)."""
    region_anchors: bool | None = None
    """Grow anchors into regions of radius r; None -> from the preset (the paper: in 2D and 3D)."""
    keep_planar: bool | None = None
    """Keep a 2D mesh in its plane (z = 0) while it deforms; off, z is free as in the released code and
    the mesh may bend out of its plane; None -> from the preset."""
    init: str = "lh"
    """FirstStage variant (Table 1): 'lh' (optimise L_h), 'arap' (ARAP result) or 'poisson'
    (Poisson solve with the handles as hard constraints); or, for an edit whose handles carry rotations,
    'transforms' (J_0 turned by them, carried to the faces by geodesic weights: supplementary, complex
    3D deformations; apap_mi.transforms; then L_h and the SecondStage from there) or
    'transforms_poisson' (the turned J_0, then the 'poisson' solve from it, then the SecondStage)."""
    stages: str = "both"
    """'both' (Alg. 1), 'first' (L_h only) or 'second' (SecondStage from J_0)."""
    lora: bool = True
    """Instance adaptation of the prior with LoRA on renders of the source (Sec. 3.2)."""
    lora_steps: int | None = None
    """LoRA steps of the instance adaptation; None -> from the preset."""
    lora_background: str | None = None
    """Background of the LoRA training renders: 'random' (a random colour per image and step) or
    'white' (the released code's pre-rendered images); None -> from the preset."""
    lora_scope: str | None = None
    """Layers of the prior the LoRA adapts: 'attention' (the attention projections, the paper's) or
    'attention+resnets' (also both convolutions of every ResNet block: in the embedded prior, whose only
    attention works at 6 x 6 pixels, the layers that see thin parts); None -> from the preset."""
    lora_dir: str | None = None
    """Load this LoRA adapter folder instead of training one: the official APAP layout
    (pytorch_lora_weights.bin + metadata.json) or ours (what a run writes to OUT/lora). Its
    metadata.json names the object when --object is not given. Needs a prior with adapters."""
    resolution: int | None = None
    """Render resolution of what the prior sees; None -> from the preset (the paper's 512 with 'sd',
    twice the embedded prior's working size with 'tiny': a 48 px model gets 96 px renders, resized
    down with antialiasing)."""
    rig: str | None = None
    """Camera rig of the renders the prior sees and LoRA trains on: '2d' (one front camera at distance
    1) or '3d' (front, right, left, back at 1.5); None -> from the preset."""
    spp: int | None = None
    """Samples per pixel of the differentiable renders (anti-aliasing); None -> from the preset."""
    seed: int = 0
    """Seed of every random choice (views, backgrounds, timesteps, noise, render samples)."""
    model: str | None = None
    """Stable Diffusion model id or local diffusers directory (prior 'sd'); a ``train-prior`` folder (prior 'tiny')
    or an exemplar set's folder (prior 'exemplar'); None: the shipped weights or set of the embedded priors."""
    object_name: str | None = None
    """Object name for the prompt / class of the prior; None -> the mesh's metadata."""
    device: str | None = None
    """Torch device of J, the solve's outputs and the prior; 'cuda' also selects cuda_ad_rgb. None ->
    'cuda' with prior 'sd' when torch finds a GPU, else 'cpu' (a prior passed to deform(): its device)."""
    variant: str | None = None
    """Mitsuba variant; None -> llvm_ad_rgb on CPU, cuda_ad_rgb on CUDA."""
    checkpoint_every: int = 50
    """Write state.pt every this many iterations (and at the end of each stage)."""
    frame_every: int = 10
    """Keep a frame for optim.gif every this many iterations (0: no animation)."""
    picture_resolution: int = 256
    """Resolution of summary.png and optim.gif frames (at least the optimiser's own)."""
    drop_floating: bool = False
    """Drop connected components that hold no anchor instead of stopping with an error."""
    torch_threads: int | None = None
    """Torch intra-op threads during the run; None -> torch's own setting (one per core). On 2 cores, two
    threads made a 2D edit with the embedded prior faster than one (``results/bench_deform.md``)."""
    trace_prior: bool = True
    """Let the prior run a faster form of its network during the SecondStage, whose weights do not change
    (``Prior.fixed_weights``; the embedded prior: a frozen TorchScript graph of its UNet, the same numbers;
    a default 2D edit took 0.89 of the time side by side, ``results/bench_deform_trace.md``). Off: the
    network's modules as they are."""
    deterministic: bool = False
    """Run Dr.Jit on one thread so the render gradients (float atomics) always sum in the same order:
    runs are then bitwise reproducible and --resume continues to exactly the uninterrupted result.
    Off by default: with several threads the order of the sums varies (gradients agree to rounding,
    which Adam can amplify on near-zero components), and one thread renders more slowly."""

    def validate(self) -> "DeformConfig":
        """Raise :class:`ConfigError` naming the first setting outside its range; returns ``self``."""
        for name, choices in CHOICES.items():
            value = getattr(self, name)
            if value not in choices and not (value is None and _DEFAULTS[name] is None):
                raise ConfigError(f"{flag_name(name)} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        if self.preset is not None and self.preset not in names_for(self.prior):
            raise ConfigError(f"preset {self.preset!r} has no settings for --prior {self.prior}; its presets: "
                              f"{', '.join(names_for(self.prior))}")
        for name in ("iters_first", "iters_second", "lora_steps", "checkpoint_every", "frame_every", "seed"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ConfigError(f"{flag_name(name)} must be 0 or more, got {value}")
        for name in ("resolution", "picture_resolution", "spp", "torch_threads", "sds_draws",
                     "sds_denoise_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"{flag_name(name)} must be at least 1, got {value}")
        for name in ("lr", "lr_second", "anchor_weight"):
            value = getattr(self, name)
            if value is not None and not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"{flag_name(name)} must be a positive number, got {value}")
        for name in ("w_h", "w_sds", "w_contact", "w_symmetry", "region_radius", "smooth_length", "min_prior_gap",
                     "sds_guidance_scale"):
            value = getattr(self, name)
            if value is not None and not (value >= 0 and math.isfinite(value)):
                raise ConfigError(f"{flag_name(name)} must be a finite number >= 0, got {value}")
        if not (self.symmetry_tolerance > 0 and math.isfinite(self.symmetry_tolerance)):
            raise ConfigError(f"{flag_name('symmetry_tolerance')} must be a positive number (of edge lengths), got "
                              f"{self.symmetry_tolerance}")
        if not 0 <= self.contact_tolerance < 1:
            raise ConfigError(f"{flag_name('contact_tolerance')} must lie in [0, 1) (a fraction of the mesh's height), "
                              f"got {self.contact_tolerance}")
        if self.trust_iou is not None and not 0 <= self.trust_iou <= 1:
            raise ConfigError(f"{flag_name('trust_iou')} must lie in [0, 1] (a silhouette IoU), got {self.trust_iou}")
        if self.sds_t_max is not None and not 0 < self.sds_t_max <= 1:
            raise ConfigError(f"{flag_name('sds_t_max')} must lie in (0, 1] (a fraction of the prior's timesteps), "
                              f"got {self.sds_t_max}")
        if self.sds_t_max_end is not None and not 0 <= self.sds_t_max_end <= 1:
            raise ConfigError(f"{flag_name('sds_t_max_end')} must lie in [0, 1] (a fraction of the prior's timesteps; "
                              f"0: no schedule), got {self.sds_t_max_end}")
        if self.lora_dir is not None:
            if self.prior == "none":
                raise ConfigError(f"{flag_name('lora_dir')} loads an adapter into the SecondStage's prior, and "
                                  "--prior none has none: drop --lora-dir or choose --prior sd (or tiny)")
            if not self.lora:
                raise ConfigError(f"{flag_name('lora_dir')} and --no-lora contradict each other: --no-lora runs the "
                                  "prior without any adapter; drop one of them")
        return self

    def resolved(self, mesh: Mesh, edit: Edit, prior=None, adapter_object_name: str | None = None) -> "DeformConfig":
        """A copy with every None replaced by its default for this mesh and edit.

        The fields of :data:`apap_mi.presets.FIELDS` come from the (preset, prior, dim) row, the preset
        being ``self.preset`` or the prior's default. A preset resolution of None means twice the loaded
        ``prior``'s working size (``prior.image_size``): it stays None until that prior is given. The
        object name is the one given, else ``adapter_object_name`` (the metadata.json of ``lora_dir``,
        as the official code's prompt), else the mesh's.
        """
        self.validate()
        dim = ("2d" if mesh.is_planar else "3d") if self.dim == "auto" else self.dim
        filled = self.preset_values(dim)
        name = filled.pop("preset")
        size = getattr(prior, "image_size", None) if prior is not None else None
        if filled["resolution"] is None and size:
            filled["resolution"] = 2 * size
        device = self.device or str(getattr(prior, "device", None) or default_device(self.prior))
        return dataclasses.replace(
            self,
            preset=name,
            dim=dim,
            **filled,
            region_radius=self.region_radius if self.region_radius is not None else edit.region_radius,
            device=device,
            variant=self.variant or ("cuda_ad_rgb" if device.startswith("cuda") else "llvm_ad_rgb"),
            object_name=self.object_name or adapter_object_name or mesh.object_name or mesh.name,
        )

    def preset_values(self, dim: str) -> dict:
        """``{"preset": name, field: value}`` for every field of :data:`apap_mi.presets.FIELDS`: the given
        value, else the (preset, prior, ``dim``) row's; the preset being ``self.preset`` or the prior's default."""
        name = self.preset if self.preset is not None else default_preset(self.prior)
        p = preset(self.prior, dim, name)
        return {"preset": name, **{f: getattr(self, f) if getattr(self, f) is not None else getattr(p, f)
                                   for f in PRESET_FIELDS}}

    @property
    def runs_second_stage(self) -> bool:
        return self.stages in ("both", "second") and self.prior != "none"

    @property
    def runs_first_stage(self) -> bool:
        return self.stages in ("both", "first") or self.prior == "none"

    @property
    def preset_skips_second_stage(self) -> bool:
        """The (resolved) preset turns a SecondStage that would run off (``skip_second_stage``): only
        where a FirstStage runs, whose L_h result is then the result (``--stages second`` asks for the
        SecondStage itself)."""
        return bool(self.skip_second_stage) and self.runs_second_stage and self.runs_first_stage

    @property
    def optimises_first_stage(self) -> bool:
        """The run makes the FirstStage's M iterations of L_h: init 'lh' or 'transforms' (the other
        variants replace the FirstStage by their result)."""
        return self.runs_first_stage and self.init in ("lh", "transforms")

    @property
    def adapts(self) -> bool:
        """The prior gets an instance adapter (trained, cached or loaded from ``lora_dir``)."""
        return self.runs_second_stage and self.lora


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(DeformConfig)}


def default_device(prior: str) -> str:
    """'cuda' for the Stable Diffusion prior when torch finds a GPU, else 'cpu' (the embedded prior's
    kernels are too small to gain from a GPU; 'none' has no prior). Imports torch only for 'sd'."""
    if prior != "sd":
        return "cpu"
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def prepare_edit(mesh: Mesh, edit: Edit, config: DeformConfig) -> Edit:
    """The edit as the optimiser uses it: validated, with region handles/anchors per the resolved config.

    The one place where the preset's region rule (the paper: handles grow in 2D only, anchors always;
    the released code: nothing grows) meets an edit; ARAP uses it too, so both methods see the same
    constraints. ``region_radius`` 0 leaves the edit exactly as listed.
    """
    edit.validate(len(mesh.V), mesh.V)
    edit = dataclasses.replace(edit, region_radius=config.region_radius)
    return edit.with_regions(mesh.V, handles=bool(config.region_handles), anchors=bool(config.region_anchors))


def field_docs(cls) -> dict[str, str]:
    """{field name: its docstring} of a dataclass whose fields are documented by a string below them.

    Read from the class's source with :mod:`ast` (no import of anything the class does not import), so
    the command line and the editor show the same words as the code.
    """
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


_JSON_TYPES = {"bool": (bool,), "int": (int,), "float": (int, float), "str": (str,)}
_TYPE_WORDS = {"bool": "true or false", "int": "a whole number", "float": "a number", "str": "a string"}


def config_from_dict(data: dict) -> DeformConfig:
    """The :class:`DeformConfig` of ``{field: value}`` read from JSON, validated.

    Raises :class:`ConfigError` naming an unknown field (with the closest known name) or a value of
    the wrong type (``"5"`` for an int, ``1`` for a bool), then whatever :meth:`DeformConfig.validate`
    refuses.
    """
    import difflib

    if not isinstance(data, dict):
        raise ConfigError(f"the config must be an object of DeformConfig fields, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(DeformConfig)}
    for name, value in data.items():
        if name not in fields:
            close = difflib.get_close_matches(str(name), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else " (see `apap-mi deform --help`; fields use _, not -)"
            raise ConfigError(f"unknown config field {name!r}{hint}")
        f = fields[name]
        kind = field_kind(f)
        if value is None and "None" in str(f.type):
            continue
        # JSON true/false are Python ints too: a bool is a number only for a bool field
        if not isinstance(value, _JSON_TYPES[kind]) or (kind != "bool" and isinstance(value, bool)):
            raise ConfigError(f"config field {name!r} must be {_TYPE_WORDS[kind]}"
                              f"{' or null' if 'None' in str(f.type) else ''}, got {value!r}")
    return DeformConfig(**data).validate()
