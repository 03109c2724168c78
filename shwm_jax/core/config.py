"""Configuration: every hyperparameter of the paper's Table 2 and §3.3.2, the budgets of
Algorithm 1 and the variant switches of docs/design.md §4, in one frozen dataclass.

``Config`` is a ``flax.struct`` dataclass, i.e. a pytree:

* fields declared with ``static(...)`` change shapes or Python control flow (network sizes,
  budgets, the variant, the env preset); they live in the tree *definition*, so two configs that
  differ in them compile separately;
* every other field is a float leaf: configs that differ only in leaves share one compilation of
  ``jax.jit(train)`` and can be stacked and ``vmap``ped.  Jitted code reads numeric
  hyperparameters from the config argument (never a closed-over Python float).

Presets (``PRESET_OVERRIDES``: preset -> the fields it sets): ``paper`` (Algorithm 1 as written),
``full`` (more envs and updates), ``rooms`` (``full``'s pre-training, phase 3 tuned for
GridNav-Rooms-13x13), ``rooms-obs`` (``rooms`` with the heads' observation embedding, not in the
paper), ``smoke`` (seconds, for tests).
``Config.validate()`` rejects out-of-range values, naming the field, the value and the range.

Variants (docs/design.md §4): ``PAPER_VARIANTS`` (the paper's ablations and the PPO baselines) and
``REPAIRED_VARIANTS`` (not in the paper: the heads' observation embedding with the potential-based
bonus, ``shwm_jax.core.bonus``; docs/design-choices.md, "The repaired agent").  ``Config.bonus``
selects the bonus's form (Eq. 27 by default; docs/design-choices.md, "The bonus's form").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from flax import struct

# The paper's variants (its Table 4's ablations) and the PPO baselines: the default rows of
# ``experiments`` (Table 4) and of the report.
PAPER_VARIANTS = (
    "shwm-nm",
    "no-map",
    "no-uncertainty-propagation",
    "no-ensemble",
    "no-bonus",
    "deterministic-latent",
    "ppo-mlp",
    "ppo-gru",
)
# Not in the paper (docs/design-choices.md, "The repaired agent"): the heads' observation embedding
# (obs_embed_dim 64) with the potential-based bonus (eta 0.1), the same without the bonus (eta 0) and
# without the map; they run only where asked for (``--variant``, ``--variants``).
# ``shwm-obs-gain``: the same agent with the episodic map-gain bonus (bonus "map-gain", eta 0.1) instead;
# ``shwm-obs-disagree``: with the online ensemble's disagreement as RND's intrinsic reward (bonus
# "disagreement", joint_training on, eta RND_ETA).
REPAIRED_VARIANTS = ("shwm-obs", "shwm-obs-no-bonus", "shwm-obs-no-map", "shwm-obs-gain", "shwm-obs-disagree")
# Not in the paper (docs/design.md §6): ``ppo-gru`` with random network distillation (Burda et al.
# 2018, ``shwm_jax.core.rnd``), a baseline with an exploration bonus of its own; it runs only where
# asked for (``--variant``, ``--variants``), like the repaired agent.
RND_VARIANTS = ("ppo-gru-rnd",)
VARIANTS = PAPER_VARIANTS + REPAIRED_VARIANTS + RND_VARIANTS
# The variants without the neural map (c = 0, U_map = 0; ``Config.use_map``).
NO_MAP_VARIANTS = ("no-map", "shwm-obs-no-map")
# The form of the uncertainty bonus (``Config.bonus``, ``shwm_jax.core.bonus``).
BONUS_FORMS = ("eq27", "potential", "non-episodic", "map-gain", "disagreement")
# The forms whose bonus is a non-episodic intrinsic return with its own value head (RND's scheme).
INTRINSIC_FORMS = ("non-episodic", "disagreement")
JOINT_PARTS = ("all", "ensemble")  # Config.joint_parts
# Not in the paper (docs/design.md §6): PPO on the observation itself, no world model, map or uncertainty.
BASELINES = ("ppo-mlp", "ppo-gru") + RND_VARIANTS
# ``ppo-gru-rnd``'s eta (A_ext + eta * A_int): RND's advantage coefficients, 2 (extrinsic) and 1
# (intrinsic), in the ratio that the minibatch-normalised advantage keeps (docs/design-choices.md).
RND_ETA = 0.5
REFERENCE_POLICIES = ("random", "oracle")
MAP_WRITE_UNCERTAINTY = ("local", "total")
MAP_READ = ("pooled", "literal")
MAP_INPUT = ("z", "z+obs")
POLICY_LATENT = ("mean", "sample")
LR_SCHEDULES = ("constant", "linear", "cosine")
# Static fields only the host-side driver reads (``runner.SeedRunner``'s checkpoint cadence): the
# programs see them at their defaults (``Config.without_host_only``) and the resume fingerprint
# (``train.run_fingerprint``) leaves them out.
HOST_ONLY_FIELDS = ("pretrain_checkpoint_every",)


def static(default: Any):
    return struct.field(pytree_node=False, default=default)


@struct.dataclass
class Config:
    # ---------------------------------------------------------------- run / env
    env_id: str = static("GridNav-Paper-8x8")
    # The observation the agents see (``env_params``): "" = the env's own default (MiniGrid: its
    # egocentric view as MiniGrid shows it, walls occlude; GridNav: its grid, the only one it has), or
    # on a MiniGrid task "egocentric" (the same), "egocentric-transparent" (xminigrid's view: walls do
    # not occlude, ``MiniGridParams.see_through_walls``) or "grid" (the grid frame of earlier rows).
    observation: str = static("")
    variant: str = static("shwm-nm")
    preset: str = static("paper")

    # ------------------------------------------- phase 1: data collection (Alg. 1)
    collect_episodes: int = static(500)  # N random-policy episodes
    train_frac: float = static(0.70)  # split by episode 70/15/15
    val_frac: float = static(0.15)

    # -------------------------------------------- phase 2: world-model pre-training
    wm_epochs: int = static(50)
    wm_batch_size: int = static(32)
    det_dim: int = static(16)  # d_t (Eq. 8)
    sto_dim: int = static(16)  # s_t (Eq. 9)
    ensemble_size: int = static(5)  # M (Eq. 12)
    wm_lr: float = 3e-4
    kl_weight: float = 0.01  # beta_KL (Eq. 28)
    logvar_min: float = -10.0  # clip of log sigma^2 (docs/design.md §3)
    logvar_max: float = 5.0
    # Scale of the reward loss's gradient that reaches the encoder (1 = the plain joint gradient of
    # Eq. 28, 0 = stop-gradient); the reward head itself always gets the full gradient (world_model).
    reward_encoder_grad: float = 0.01
    # Free bits (Kingma et al. 2016): the KL term of the loss is sum_j max(kl_free_bits, E_batch KL_j)
    # over the stochastic dims j (nats per dim; a dim below the threshold gets no KL gradient).
    # 0 = the plain Eq. 30 KL, with which s collapsed to the prior (test U_enc 1.000); 0.5 gives
    # U_enc 0.25 at the paper preset (paper: 0.241), recon unchanged (docs/design-choices.md).
    kl_free_bits: float = 0.5
    # Pre-training runs in compiled chunks of this many epochs, with a checkpoint of the partial state
    # (world-model parameters, Adam state, epochs done, history so far) after every chunk but the
    # last, so a preempted run (SIGTERM, Ctrl-C, SIGKILL) loses at most this many epochs on --resume.
    # Host-only (HOST_ONLY_FIELDS): it changes no number and no compiled program except the chunk
    # length, and is not part of the resume fingerprint, so it may differ on --resume.
    pretrain_checkpoint_every: int = static(5)

    # ------------------------------------------------------ neural map (Eq. 16-23)
    map_size: int = static(0)  # 0 -> 2N+1 (17 for the 8x8 env), start-relative frame
    feature_dim: int = static(64)
    map_write_uncertainty: str = static("local")  # "local" (default) | "total" (literal Eq. 18)
    # Eq. 20-22 over the cells: "pooled" (default) = the unwritten cells (all M = 0, U = 1) form one
    # "unknown" slot; "literal" = every cell its own softmax term (neural_map module docstring).
    map_read: str = static("pooled")
    # What the map's write f (Eq. 17) and query MLP_query (Eq. 19) see: "z" (the paper) or "z+obs" =
    # [z; the heads' trainable observation embedding] (needs obs_embed_dim > 0; not in the paper), so
    # that PPO can shape what the map stores and asks for (docs/design-choices.md, "What the map stores").
    map_input: str = static("z")
    map_alpha: float = 0.5  # Eq. 17
    map_beta: float = 0.3  # Eq. 18
    map_gamma: float = 2.0  # Eq. 20 uncertainty penalty
    map_smooth_weight: float = 0.001  # lambda_map (Eq. 23, 28)
    u_enc_scale: float = 0.1  # Eq. 15: U_enc / 10
    u_dyn_scale: float = 0.1  # Eq. 15: U_dyn / 10

    # -------------------------------------------------------- phase 3: PPO (Eq. 24-27)
    # The z of the policy input [z; c; U_total] and of the map (Eq. 24), in training and in
    # evaluation alike: "mean" = [d; mu], "sample" = [d; mu + sigma*eps] (Eq. 10).  A policy
    # trained on samples and evaluated on means sees another input distribution (docs/design-choices.md).
    policy_latent: str = static("mean")
    # Joint training (docs/design.md §3): off = the encoder and world model are frozen in phase 3; on = the
    # world-model losses of Eq. 28 (recon + kl_weight*KL + dyn + reward, ``world_model.joint_update``)
    # keep training on the rollout transitions.
    joint_training: bool = static(False)
    # What the joint steps train (``world_model.joint_update``): "all" (Eq. 28: encoder, decoder, ensemble
    # and reward head) or "ensemble" (the transition ensemble alone, on the phase-2 encoder's latents:
    # the online disagreement's fixed feature space, docs/design-choices.md "The bonus's form").
    joint_parts: str = static("all")
    # Not in the paper: the width of a trainable embedding of the observation (ReLU(Dense(flat obs)),
    # ``agent.ObsEmbed``) that the policy and value heads see beside [z; c; U_total] (Eq. 24), so
    # that PPO can shape a view of the observation while the encoder stays frozen.  0 (default) =
    # the paper's input [z; c; U_total] only (docs/design-choices.md, "The policy's view of the obs").
    obs_embed_dim: int = static(0)
    num_envs: int = static(1)
    rollout_steps: int = static(50)  # steps per env per update (one episode at the paper's budget)
    num_updates: int = static(100)  # Alg. 1: 100 episodes, one update each
    ppo_epochs: int = static(4)
    num_minibatches: int = static(1)  # minibatches split environments, not time
    updates_per_chunk: int = static(10)  # phase 3 runs as compiled chunks of updates
    policy_lr: float = 1e-4
    # optax schedule of policy_lr over phase 3's num_updates * ppo_epochs * num_minibatches Adam
    # steps: "constant", "linear" (to 0, PureJaxRL's anneal_lr) or "cosine" (to 0).
    lr_schedule: str = static("constant")
    discount: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.01
    max_grad_norm: float = 0.5
    eta: float = 0.01  # uncertainty bonus (Eq. 27)
    # The form of the bonus (``shwm_jax.core.bonus``; docs/design-choices.md, "The bonus's form"):
    # "eq27" (default) = the paper's per-step r + eta * U_total; "potential" = potential-based
    # shaping eta * (gamma * Phi(s') - Phi(s)) with Phi = U_total (Ng et al. 1999), which cannot pay
    # for staying alive; "non-episodic" = RND's (Burda et al. 2018) intrinsic return, normalised and
    # learned by a second value head (``value_int``), never cut by the end of an episode;
    # "map-gain" = r + eta * (the drop of the map's U at the cell each step writes), an episodic
    # information gain, bounded per episode by the map's cell count (not in the paper);
    # "disagreement" = RND's scheme ("non-episodic") with U_dyn of the step's prediction alone as the
    # intrinsic reward, the ensemble trained on in phase 3 (joint_training required), so that the
    # disagreement falls where the agent has been (Pathak et al. 2019; not in the paper).
    bonus: str = static("eq27")
    int_discount: float = 0.99  # the discount of the non-episodic intrinsic return (RND's gamma_int)
    eps_max: float = 0.3  # Eq. 25
    eps_min: float = 0.01
    eps_decay: float = 0.995

    # The baselines' width H (``baselines.BaselineNet``: embedding, MLP torso or GRU, head layers).
    baseline_hidden: int = static(128)
    # The baselines' observation encoder (``baselines`` module docstring): "dense" (default) = Dense(H)
    # on the flattened observation; "conv" = a per-cell tile embedding, up to three 2x2 convs (16, 32,
    # 64 channels), then Dense(H).  Baselines only.
    baseline_encoder: str = static("dense")
    # The baselines' torso input with [one_hot(previous action); previous reward] after the encoder's
    # (XLand-MiniGrid's GRU-PPO recipe; 0 at an episode's first step).  Baselines only.
    baseline_prev_action_reward: bool = static(False)
    # ``ppo-gru-rnd`` only (``shwm_jax.core.rnd``; docs/design-choices.md, "The RND baseline"): the
    # random target f and the trained predictor f^ are both Dense(rnd_hidden) -> ReLU ->
    # Dense(rnd_hidden) -> ReLU -> Dense(rnd_embed_dim) on the normalised observation; each sample
    # of a minibatch enters the predictor's loss with probability rnd_update_proportion (RND's
    # proportion of experience used for training the predictor; 1 = all, for small batches).
    rnd_hidden: int = static(128)
    rnd_embed_dim: int = static(64)
    rnd_update_proportion: float = 0.25

    # ---------------------------------------------------------------- evaluation
    eval_episodes: int = static(1000)

    # ------------------------------------------------------------ derived switches
    @property
    def uses_world_model(self) -> bool:
        """False for the baselines (docs/design.md §6): phases 1-2 are skipped, PPO sees the observation."""
        return self.variant not in BASELINES

    @property
    def uses_rnd(self) -> bool:
        """``ppo-gru-rnd`` (``RND_VARIANTS``): the baseline with RND's predictor, target and intrinsic
        value head (``shwm_jax.core.rnd``)."""
        return self.variant in RND_VARIANTS

    @property
    def use_map(self) -> bool:
        """``no-map`` and ``shwm-obs-no-map`` (``NO_MAP_VARIANTS``): c = 0 and U_map = 0 (docs/design.md
        §4); the baselines have no map either."""
        return self.variant not in NO_MAP_VARIANTS and self.uses_world_model

    @property
    def propagate_uncertainty(self) -> bool:
        """``no-uncertainty-propagation``: U_total only feeds the bonus; gamma = 0."""
        return self.variant != "no-uncertainty-propagation"

    @property
    def stochastic_latent(self) -> bool:
        """``deterministic-latent``: s = mu, no KL, U_enc = 0."""
        return self.variant != "deterministic-latent"

    @property
    def latent_dim(self) -> int:
        return self.det_dim + self.sto_dim

    def resolved_map_size(self, grid_size: int) -> int:
        return self.map_size if self.map_size > 0 else 2 * grid_size + 1

    @property
    def env_params(self):
        """The env's params as this config's agents see it: ``envs.PRESETS[env_id]`` with
        ``observation`` (when set) in place of the preset's own."""
        import envs  # local import: envs does not depend on shwm_jax

        params = envs.PRESETS[self.env_id]
        if self.observation and hasattr(params, "observation"):
            transparent = self.observation == "egocentric-transparent"
            kind = "egocentric" if transparent else self.observation
            params = params.replace(observation=kind, see_through_walls=transparent)
        return params

    @property
    def observation_kind(self) -> str:
        """The observation the agents see: "egocentric", "egocentric-transparent" or "grid" (every
        GridNav env's)."""
        params = self.env_params
        kind = getattr(params, "observation", "grid")
        if kind == "egocentric" and params.see_through_walls:
            return "egocentric-transparent"
        return kind

    def make_env(self):
        """``(env, params)`` as ``envs.make`` returns them, with ``env_params``."""
        import envs

        env, _ = envs.make(self.env_id)
        return env, self.env_params

    # ------------------------------------------------------------------ methods
    def replace(self, **updates) -> Config:  # noqa: D401 (flax provides this; typed here)
        return dataclasses.replace(self, **updates)

    def for_variant(self, variant: str) -> Config:
        """The config with ``variant`` set and the numbers it implies (docs/design.md §4)."""
        cfg = self.replace(variant=variant)
        if variant == "no-ensemble":
            cfg = cfg.replace(ensemble_size=1)
        elif variant == "no-bonus":
            cfg = cfg.replace(eta=0.0)
        elif variant == "no-uncertainty-propagation":
            cfg = cfg.replace(map_gamma=0.0)
        elif variant in RND_VARIANTS:  # RND's non-episodic intrinsic return, no epsilon (design.md §6)
            cfg = cfg.replace(eta=RND_ETA, eps_max=0.0, eps_min=0.0, obs_embed_dim=0, bonus="non-episodic")
        elif variant in BASELINES:  # plain PPO: no bonus, no epsilon-random actions (docs/design.md §6)
            # (and no extra observation embedding: the baseline's network sees the observation)
            cfg = cfg.replace(eta=0.0, eps_max=0.0, eps_min=0.0, obs_embed_dim=0, bonus="eq27")
        elif variant == "shwm-obs-disagree":  # the repaired agent with RND's weighting of A_int
            fields = dict(bonus="disagreement", eta=RND_ETA, joint_training=True, joint_parts="ensemble")
            cfg = cfg.replace(obs_embed_dim=64, **fields)
        elif variant in REPAIRED_VARIANTS:  # the same settings on every env (docs/design-choices.md)
            eta = 0.0 if variant == "shwm-obs-no-bonus" else 0.1
            form = "map-gain" if variant == "shwm-obs-gain" else "potential"
            cfg = cfg.replace(obs_embed_dim=64, bonus=form, eta=eta)
        return cfg

    def without_host_only(self) -> Config:
        """This config with the ``HOST_ONLY_FIELDS`` at their defaults: what compiled programs see."""
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        return self.replace(**{name: defaults[name] for name in HOST_ONLY_FIELDS})

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            try:
                v = v.item()  # a 0-d array leaf
            except AttributeError:
                pass
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(
                f"unknown Config field(s) {sorted(unknown)}; allowed: {', '.join(sorted(names))}"
            )
        if "observation" not in d and str(d.get("env_id", "")).startswith("MiniGrid-"):
            # a record from before the field: every MiniGrid agent then saw the grid frame
            d = {**d, "observation": "grid"}
        return cls(**d)

    def observation_record(self) -> dict[str, Any]:
        """What the agents saw, for a run's records: ``observation`` (``observation_kind``) and
        ``obs_shape``."""
        return {"observation": self.observation_kind, "obs_shape": list(self.env_params.obs_shape)}

    def validate(self, grid_size: int | None = None) -> Config:
        """Raise ``ValueError`` naming the field, its value and the allowed range."""
        import envs  # local import: envs does not depend on shwm_jax

        def bad(name, allowed):
            raise ValueError(f"Config.{name}={getattr(self, name)!r} is invalid; allowed: {allowed}")

        if self.env_id not in envs.PRESETS:
            bad("env_id", ", ".join(envs.PRESETS))
        own = getattr(envs.PRESETS[self.env_id], "observation", None)
        kinds = ("", "egocentric", "egocentric-transparent", "grid") if own is not None else ("", "grid")
        if self.observation not in kinds:
            bad("observation", f"{', '.join(repr(k) for k in kinds)} for {self.env_id}")
        if self.variant not in VARIANTS:
            bad("variant", ", ".join(VARIANTS))
        if self.preset not in PRESETS and self.preset != "custom":
            bad("preset", ", ".join(PRESETS) + ", custom")
        if self.map_write_uncertainty not in MAP_WRITE_UNCERTAINTY:
            bad("map_write_uncertainty", ", ".join(MAP_WRITE_UNCERTAINTY))
        if self.map_read not in MAP_READ:
            bad("map_read", ", ".join(MAP_READ))
        if self.map_input not in MAP_INPUT:
            bad("map_input", ", ".join(MAP_INPUT))
        if self.policy_latent not in POLICY_LATENT:
            bad("policy_latent", ", ".join(POLICY_LATENT))
        if self.lr_schedule not in LR_SCHEDULES:
            bad("lr_schedule", ", ".join(LR_SCHEDULES))
        if self.bonus not in BONUS_FORMS:
            bad("bonus", ", ".join(BONUS_FORMS))
        positive_ints = (
            "collect_episodes wm_epochs wm_batch_size det_dim sto_dim ensemble_size feature_dim "
            "num_envs rollout_steps num_updates ppo_epochs num_minibatches updates_per_chunk eval_episodes "
            "pretrain_checkpoint_every baseline_hidden rnd_hidden rnd_embed_dim"
        ).split()
        for name in positive_ints:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "an integer >= 1")
        if not isinstance(self.map_size, int) or self.map_size < 0:
            bad("map_size", "0 (= 2N+1) or an integer >= 2N+1")
        for name in ("train_frac", "val_frac"):
            if not (0.0 < getattr(self, name) < 1.0):
                bad(name, "(0, 1)")
        if self.train_frac + self.val_frac >= 1.0:
            bad("val_frac", f"(0, {1.0 - self.train_frac:g}) so that the test split is non-empty")
        for name in ("wm_lr", "policy_lr"):
            v = _num(getattr(self, name))
            if not (v > 0 and math.isfinite(v)):
                bad(name, "a finite number > 0")
        for name in (
            "kl_weight",
            "map_smooth_weight",
            "u_enc_scale",
            "u_dyn_scale",
            "vf_coef",
            "ent_coef",
            "eta",
            "map_gamma",
            "kl_free_bits",
        ):
            v = _num(getattr(self, name))
            if not (v >= 0 and math.isfinite(v)):
                bad(name, "a finite number >= 0")
        if self.joint_parts not in JOINT_PARTS:
            bad("joint_parts", ", ".join(JOINT_PARTS))
        if self.joint_parts != "all" and not self.joint_training:
            bad("joint_parts", "'all' without joint_training (no joint steps to restrict)")
        if not isinstance(self.joint_training, bool):
            bad("joint_training", "True or False")
        d = self.obs_embed_dim
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            bad("obs_embed_dim", "an int >= 0 (0 = the paper's policy input)")
        if not (0.0 <= _num(self.reward_encoder_grad) <= 1.0):
            bad("reward_encoder_grad", "[0, 1]")
        if not _num(self.max_grad_norm) > 0:
            bad("max_grad_norm", "a number > 0")
        for name in ("map_alpha", "map_beta", "discount", "gae_lambda", "eps_max", "eps_min", "eps_decay"):
            if not (0.0 <= _num(getattr(self, name)) <= 1.0):
                bad(name, "[0, 1]")
        if not (0.0 <= _num(self.int_discount) < 1.0):  # never cut: < 1 keeps the return finite
            bad("int_discount", "[0, 1) (the non-episodic intrinsic return is never cut, so it must be < 1)")
        if not (0.0 < _num(self.clip_eps) < 1.0):
            bad("clip_eps", "(0, 1)")
        if _num(self.eps_min) > _num(self.eps_max):
            raise ValueError(
                f"Config.eps_min={_num(self.eps_min)!r} is larger than "
                f"Config.eps_max={_num(self.eps_max)!r}; "
                "allowed: eps_min <= eps_max"
            )
        if _num(self.logvar_min) >= _num(self.logvar_max):
            bad("logvar_min", f"< logvar_max={_num(self.logvar_max)!r}")
        if self.num_envs % self.num_minibatches != 0:
            bad("num_minibatches", f"a divisor of num_envs={self.num_envs}")
        plain_baseline = self.variant in BASELINES and not self.uses_rnd
        if plain_baseline and (_num(self.eta) != 0.0 or _num(self.eps_max) != 0.0):
            raise ValueError(
                f"Config.eta={_num(self.eta)!r} / eps_max={_num(self.eps_max)!r} do not apply to the "
                f"baseline {self.variant!r} (plain PPO, no bonus, no epsilon); "
                "allowed: 0 and 0 (Config.for_variant)"
            )
        if self.uses_rnd and _num(self.eps_max) != 0.0:
            bad("eps_max", f"0 for {self.variant!r} (its actions are pi's own; Config.for_variant)")
        if self.uses_rnd and self.bonus != "non-episodic":
            bad("bonus", f"'non-episodic' for {self.variant!r} (RND's intrinsic return; Config.for_variant)")
        if self.bonus == "disagreement" and not self.joint_training:
            bad(
                "joint_training",
                "True with bonus='disagreement' (a frozen ensemble's disagreement does not fall where "
                "the agent has been)",
            )
        if self.bonus == "disagreement" and not self.uses_world_model:
            bad("bonus", f"not 'disagreement' for {self.variant!r}, which has no ensemble")
        if self.bonus == "map-gain" and self.uses_world_model and not self.use_map:
            bad("bonus", f"not 'map-gain' for {self.variant!r}, which has no map to gain from")
        if plain_baseline and self.bonus != "eq27":
            bad("bonus", f"'eq27' for the baseline {self.variant!r} (plain PPO, no bonus; for_variant)")
        if self.map_input == "z+obs" and self.uses_world_model and self.obs_embed_dim == 0:
            bad("map_input", "'z' when obs_embed_dim = 0 ('z+obs' reads the heads' observation embedding)")
        if self.variant in BASELINES and self.obs_embed_dim != 0:
            bad("obs_embed_dim", f"0 for the baseline {self.variant!r} (its network sees the obs already)")
        if self.baseline_encoder not in ("dense", "conv"):
            bad("baseline_encoder", "'dense', 'conv'")
        if not isinstance(self.baseline_prev_action_reward, bool):
            bad("baseline_prev_action_reward", "True or False")
        for name, default in (("baseline_encoder", "dense"), ("baseline_prev_action_reward", False)):
            if self.uses_world_model and getattr(self, name) != default:
                only = "/".join(BASELINES)
                bad(name, f"{default!r} for variant {self.variant!r} (it applies to {only} only)")
        if not 0.0 < _num(self.rnd_update_proportion) <= 1.0:
            bad("rnd_update_proportion", "(0, 1] (the fraction of a minibatch the RND predictor trains on)")
        for f in dataclasses.fields(self):  # rnd_*: ppo-gru-rnd's own fields (``shwm_jax.core.rnd``)
            if f.name.startswith("rnd_") and not self.uses_rnd and _num(getattr(self, f.name)) != f.default:
                bad(f.name, f"{f.default!r} for variant {self.variant!r} (it applies to ppo-gru-rnd only)")
        if self.variant == "no-ensemble" and self.ensemble_size != 1:
            bad("ensemble_size", "1 for variant 'no-ensemble' (use Config.for_variant)")
        if grid_size is None:
            grid_size = self.env_params.size
        need = 2 * grid_size - 1  # any offset pos - start in [-(N-3), N-3] must fit; 2N+1 by default
        if self.map_size and self.map_size < need:
            bad(
                "map_size",
                f"0 (= 2N+1 = {2 * grid_size + 1}) or an integer >= {need} "
                f"for a {grid_size}x{grid_size} grid",
            )
        # The batch must fit the training split (each episode has at least one transition).
        n_train = int(self.collect_episodes * self.train_frac)
        if n_train < 1:
            bad("collect_episodes", f"large enough that train_frac={self.train_frac} of it is >= 1 episode")
        n_val = int(self.collect_episodes * self.val_frac)
        if self.uses_world_model and (n_val < 1 or self.collect_episodes - n_train - n_val < 1):
            bad(
                "collect_episodes",
                f"large enough that the validation (val_frac={self.val_frac}) and test splits hold >= 1 "
                f"episode each (they get {n_val} and {self.collect_episodes - n_train - n_val})",
            )
        max_len = self.env_params.max_steps
        if self.wm_batch_size > n_train * max_len:
            bad("wm_batch_size", f"<= the training split's capacity ({n_train * max_len} transitions)")
        return self


def _num(v) -> float:
    try:
        return float(v)
    except TypeError:  # array leaf
        return float(v.item())


# ------------------------------------------------------------------------------- presets
_FULL = {
    "collect_episodes": 500,
    "wm_epochs": 20,
    "wm_batch_size": 256,
    "num_envs": 64,
    "rollout_steps": 50,
    "num_updates": 150,
    "num_minibatches": 2,
    "updates_per_chunk": 25,
    "policy_lr": 5e-4,
}
# full's pre-training, phase 3 tuned on GridNav-Rooms-13x13 (docs/experiments/rooms-tuning.md)
_ROOMS = {
    **_FULL,
    "num_envs": 128,
    "rollout_steps": 100,
    "num_updates": 300,
    "num_minibatches": 4,
    "updates_per_chunk": 10,
    "policy_lr": 1e-3,
    "lr_schedule": "linear",
    "ent_coef": 0.003,
}
# Every preset: the Config fields it sets (the others keep their defaults), in the order the
# command lines list them.  ``get_preset`` reads it; ``PRESETS`` is its keys.
PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "paper": {},  # Algorithm 1 as written: the defaults
    "full": _FULL,
    "rooms": _ROOMS,
    "rooms-obs": {**_ROOMS, "obs_embed_dim": 64},  # rooms + the heads' obs embedding (not in the paper)
    "smoke": {
        "collect_episodes": 20,
        "wm_epochs": 2,
        "wm_batch_size": 32,
        "num_envs": 4,
        "rollout_steps": 16,
        "num_updates": 4,
        "num_minibatches": 2,
        "updates_per_chunk": 2,
        "eval_episodes": 32,
    },
}
PRESETS = tuple(PRESET_OVERRIDES)


def get_preset(name: str, **overrides) -> Config:
    """``paper`` (Algorithm 1 as written), ``full``, ``rooms``, ``rooms-obs`` (``rooms`` with
    ``obs_embed_dim=64``, not in the paper) or ``smoke`` (``PRESET_OVERRIDES``), with field overrides."""
    if name not in PRESET_OVERRIDES:
        raise ValueError(f"unknown preset {name!r}; allowed: {', '.join(PRESETS)}")
    cfg = Config(preset=name, **PRESET_OVERRIDES[name])
    return cfg.replace(**overrides) if overrides else cfg
