"""ANCHOR: KL-anchored checkpoint adaptation (the thesis, chapter 4): CQL pretraining, then online
fine-tuning without offline replay with the actor pulled toward the frozen offline policy.

Relative to cql.py: online, the actor loss adds beta_t * KL(pi_phi(.|s) || pi_off(.|s)) on online-buffer
states (Eq. 4.1), pi_off the actor at the end of the offline phase, with the closed-form KL of the
Gaussians before the tanh (the same bijection squashes both, so the KL is unchanged); beta_t =
beta_0 * max(1 - t / T_KL, 0); the critic keeps a residual CQL term alpha_on (Eq. 4.2; Table C.1).
Pretraining is cql.py's, so an offline.pt of cql.py loads with --load-offline.

  python algos/anchor.py --env kitchen-mixed --load-offline runs/<cql run>/offline.pt
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

# Before torch loads OpenMP (which reads it once): idle threads spin (ACTIVE), so that a run alone on its
# cores has their full speed (sleeping ones cost it 1.3-3x; tests/README.md). Runs side by side must not
# spin on shared cores: --threads C/R each (torch_device warns; sweep.py sets PASSIVE). A value you set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "ACTIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import data  # noqa: E402

ALGO = "anchor"
STARTS_FROM = ("cql", "anchor", "calql", "porl", "wsrl")  # --load-offline: any CQL-family pretraining


# ---- config ----
# This file's flags and presets: the shared fields first, in the same order in every file, then the method's.
NonNegInt = Annotated[int, "int >= 0"]  # each numeric flag's domain rides on its type (tyro ignores it)
PosInt = Annotated[int, "int >= 1"]
Positive = Annotated[float, "> 0"]
NonNeg = Annotated[float, ">= 0"]
Unit = Annotated[float, "in [0, 1]"]
Seed = Annotated[int, "int in [0, 2^32)"]


@dataclass
class Args:
    # GENERAL
    env: str = "pointmaze-umaze"  # task name; `python algos/data.py` lists the 12 tasks
    seed: Seed = 0  # seed of torch, numpy, the batches and the env resets (numpy takes seeds below 2^32)
    dataset: Optional[str] = None  # Minari id, D4RL .hdf5 or AWAC .npy paths (a,b); default the task's
    run_dir: Optional[str] = None  # where the run writes; default runs/{env}__{algo}__s{seed}__{time}-{pid}
    resume: Optional[str] = None
    """RUN_DIR of an interrupted run, continued from its last checkpoint and config.json; only --online-steps
    (longer), --device, --threads, --checkpoint-every, --log-every, --track, --wandb-project may differ"""
    load_offline: Optional[str] = None  # an offline.pt to start from: skips the offline phase
    device: str = "auto"  # torch device; auto picks cuda when available
    compile: bool = False  # torch.compile the update step
    compile_mode: Literal["default", "reduce-overhead", "max-autotune"] = "default"  # reduce-overhead: graphs
    act_before_update: bool = False  # online: act before the update (on a GPU the env step overlaps it)
    threads: NonNegInt = 0  # torch's CPU threads (0: one per core); N runs on C cores side by side: C / N
    track: bool = False  # also log to Weights & Biases (needs `pip install wandb`)
    wandb_project: str = "anchor-o2o"  # W&B project, with --track
    maze_start: Optional[tuple[NonNegInt, NonNegInt]] = None  # start cell (row, column); default the task's
    maze_goal: Optional[tuple[NonNegInt, NonNegInt]] = None  # goal cell (row, column); default the task's
    # TRAINING
    offline_steps: NonNegInt = 10_000  # offline gradient steps (0: none, online starts from initial weights)
    online_steps: NonNegInt = 15_000  # online env steps (the warm-up included; 0: the offline phase only)
    batch_size: PosInt = 256  # transitions per gradient step
    utd: PosInt = 1
    """critic steps per online env step (update-to-data ratio); above 1 as WSRL's update_high_utd: one batch
    of utd x --batch-size split into utd minibatches, a critic step on each, then one actor step on all"""
    warmup_steps: NonNegInt = 5_000
    """online steps collected by the frozen pretrained policy before the first online update, which comes once
    the buffer holds a batch (per method as WSRL's launchers: CQL, Cal-QL, IQL 0; ANCHOR, WSRL 5,000; C.1)"""
    gamma: Unit = 0.99  # discount
    tau: Annotated[float, "in (0, 1]"] = 0.005  # target network soft-update rate
    actor_lr: Positive = 1e-4  # actor Adam learning rate
    critic_lr: Positive = 3e-4  # critic Adam learning rate
    online_actor_lr: Optional[Positive] = None  # actor learning rate online (default --actor-lr; Fig. 3.3)
    online_critic_lr: Optional[Positive] = None  # critic learning rate online (default --critic-lr; Fig. 3.3)
    temperature_lr: Positive = 1e-4  # entropy temperature Adam learning rate
    init_temperature: Positive = 1.0  # initial entropy temperature (target entropy is -|A|)
    # NETWORK
    num_critics: Annotated[int, "int >= 2"] = 2  # Q-ensemble size
    critic_hidden: tuple[PosInt, ...] = (128, 128)  # hidden sizes of each critic member (LayerNorm + ReLU)
    actor_hidden: tuple[PosInt, ...] = (256, 256)  # hidden sizes of the actor (LayerNorm + ReLU)
    critic_layernorm: bool = True  # LayerNorm in the critic's hidden layers (thesis Fig. 3.3: without)
    actor_layernorm: bool = True  # LayerNorm in the actor's hidden layers (thesis Fig. 3.3: without)
    std_parameterization: Literal["exp", "uniform"] = "exp"
    """policy std: exp, a state-dependent log-std head; uniform, one learned log-std per action dimension
    (WSRL: antmaze and IQL uniform, adroit and kitchen exp); either way clipped to [1e-5, 10] as WSRL's"""
    kernel_scale_final: Optional[Positive] = None
    """initial gain of the last hidden layer of actor and critics: orthogonal, zero bias (WSRL's
    kernel_scale_final: 1e-2 on antmaze and adroit, unset on kitchen); None: PyTorch's default init"""
    # LOGGING
    eval_every: PosInt = 2_500  # online env steps between evaluations (and one at online step 0)
    eval_episodes: PosInt = 10  # episodes per evaluation (deterministic actions, separate eval env)
    eval_starts: Literal["fixed", "fresh", "both"] = "fixed"
    """start states of the evaluation episodes: fixed, the same ones at every evaluation (this project's bed);
    fresh, new ones at every evaluation, as WSRL's one eval env seeded once per run (the thesis's protocol);
    both: each evaluation plays both (evals.csv: fresh_success_rate too). Training is the same with any"""
    eval_envs: NonNegInt = 0
    """evaluation episodes played at once in worker processes (0: one per core the run's threads leave free,
    at most --eval-episodes; 1: one after the other in this process); the results are the same"""
    offline_eval_every: NonNegInt = 5_000  # offline gradient steps between evaluations (0: none)
    log_every: PosInt = 1_000  # steps between TensorBoard scalars and the progress line
    checkpoint_every: PosInt = 5_000  # steps between resumable checkpoints (online: at the next episode end)
    save_offline_every: NonNegInt = 0
    """offline gradient steps between kept offline checkpoints offline_{step}.pt, each loadable with
    --load-offline: fine-tuning from policies of different quality (thesis Fig. 5.6); 0: offline.pt only"""
    diagnostics: bool = False
    """online: Q-update volatility to diagnostics.csv, and snapshots for plots/diagnostics.py (SQOR, SQOG)"""
    snapshot_every: PosInt = 1_000  # with --diagnostics: online steps between snapshots diagnostics/step_t.pt
    snapshot_until: NonNegInt = 30_000  # with --diagnostics: the last online step with a snapshot (the 30K)
    # CQL SPECIFIC
    alpha_off: NonNeg = 5.0  # CQL penalty weight offline
    alpha_on: NonNeg = 0.0  # residual CQL penalty weight online (Eq. 4.2; Table C.1)
    cql_n_actions: PosInt = 4  # logsumexp actions per state of each kind (uniform, policy, next-state policy)
    cql_importance_sample: bool = True  # importance-sampled logsumexp (less each sample's log-density)
    cql_temperature: Positive = 1.0  # temperature of the logsumexp
    cql_lagrange: bool = False
    """the CQL weight is a Lagrange multiplier (init 1) on the gap, in alpha's place; alpha > 0 only turns the
    term on (antmaze; WSRL's cql_autotune_alpha)"""
    cql_target_gap: Annotated[float, "finite"] = 0.8  # with --cql-lagrange: target of logsumexp - Q(data)
    cql_multiplier_lr: Positive = 3e-4  # the Lagrange multiplier's Adam rate (WSRL's cql_alpha_lagrange)
    max_target_backup: bool = False
    """TD target: max over cql_n_actions next actions of the min over 2 target members (every paper domain, as
    WSRL's cql_max_target_backup)"""
    critic_shift_alpha: NonNeg = 0.0
    """alpha_KL of Eq. 3.5: online, the critic loss adds alpha_KL E_s KL(softmax_a Q_off(s, .) || softmax_a
    Q(s, .)) to the frozen offline critic (0: off)"""
    critic_shift_actions: PosInt = 10  # fixed uniform actions (from --seed) beside the data's in the softmax
    offline_ratio: Unit = 0.0  # share of offline transitions in online batches (0: no offline replay)
    # ANCHOR SPECIFIC
    beta0: NonNeg = 1.0  # initial KL weight beta_0 (0: the no-KL ablation)
    t_kl: PosInt = 5_000  # KL annealing interval T_KL in online env steps
    kl_schedule: Literal["linear", "constant", "adaptive"] = "linear"
    """linear: beta_0 max(1 - t/T_KL, 0) (the thesis); constant: beta_0 throughout (fixed-KL ablation);
    adaptive: dual ascent beta <- max(beta + kl_dual_lr (KL - budget_t), 0) per update, budget_t =
    kl_budget0 (1 + t / T_KL) loosening linearly, and beta = 0 after T_KL (beyond the thesis)"""
    kl_budget0: Positive = 0.5  # adaptive: the KL budget (nats) at online step 0; it doubles by T_KL
    kl_dual_lr: Positive = 1e-3  # adaptive: dual-ascent step size of beta per update


# Protocol §5 per domain (WSRL's experiments/configs/{cql,sac}_config.py and train_config.py); the warm-up is
# each method's (Args.warmup_steps); the pointmaze preset is a project choice that is fast on 2 CPU cores.
PRESETS = {
    "antmaze": dict(offline_steps=1_000_000, online_steps=400_000, batch_size=512, num_critics=10,
                    critic_hidden=(256, 256, 256, 256), actor_hidden=(256, 256), alpha_off=5.0,
                    cql_n_actions=10, cql_importance_sample=True, cql_lagrange=True, max_target_backup=True,
                    std_parameterization="uniform", kernel_scale_final=1e-2, eval_every=5_000,
                    eval_episodes=20, offline_eval_every=100_000, log_every=5_000, checkpoint_every=50_000),
    "adroit": dict(offline_steps=40_000, online_steps=400_000, batch_size=512, num_critics=10,
                   critic_hidden=(512, 512, 512), actor_hidden=(512, 512), alpha_off=1.0, cql_n_actions=10,
                   cql_importance_sample=True, max_target_backup=True, kernel_scale_final=1e-2,
                   eval_every=5_000, eval_episodes=20, offline_eval_every=10_000, log_every=5_000,
                   checkpoint_every=50_000),
    "kitchen": dict(offline_steps=250_000, online_steps=400_000, batch_size=512, num_critics=10,
                    critic_hidden=(512, 512, 512), actor_hidden=(512, 512, 512), alpha_off=5.0,
                    cql_n_actions=10, cql_importance_sample=False, max_target_backup=True, eval_every=5_000,
                    eval_episodes=20, offline_eval_every=50_000, log_every=5_000, checkpoint_every=50_000),
    "pointmaze": dict(),  # the Args defaults above
}
TASK_PRESETS = {  # Table C.1 (alpha_on, T_KL, beta_0); pointmaze: a project choice
    "antmaze-large-diverse": dict(alpha_on=0.0, t_kl=80_000, beta0=0.4),
    "antmaze-large-play": dict(alpha_on=0.0, t_kl=80_000, beta0=0.2),
    "antmaze-ultra-diverse": dict(alpha_on=0.0, t_kl=400_000, beta0=1.0),
    # door: Table C.1's UTD 16 ("the WSRL setting", §C.4) in WSRL's high-UTD form, as WSRL's launcher runs
    # its UTD (256 x 4): 16 critic steps on the minibatches of a batch of 16 x 512, then one actor step on it
    "door-binary": dict(utd=16, alpha_on=0.0, t_kl=40_000, beta0=0.2),
    "pen-binary": dict(alpha_on=0.0, t_kl=80_000, beta0=1.0),
    "relocate-binary": dict(alpha_on=0.0, t_kl=80_000, beta0=0.0),
    "kitchen-partial": dict(alpha_on=1.0, t_kl=160_000, beta0=1.0),
    "kitchen-mixed": dict(alpha_on=1.0, t_kl=160_000, beta0=1.0),
    "kitchen-complete": dict(alpha_on=0.0, t_kl=160_000, beta0=0.0),
    # a mid-distance pair: the far (1,1)->(6,6) is not solved within a CPU budget (0/10 after 18K updates)
    "pointmaze-medium": dict(offline_steps=18_000, online_steps=12_000, tau=0.005, maze_goal=(4, 4)),
    "pointmaze-large": dict(offline_steps=30_000, online_steps=30_000, tau=0.005),
}


def preset(env: str) -> Args:
    """Args with the task's protocol defaults filled in (ANCHOR's online settings from Table C.1)."""
    task = data.get_task(env)
    values = {**PRESETS[task.domain], **TASK_PRESETS.get(env, {})}
    return Args(env=env, **values)


# ---- networks ----
# Shared: the same, byte for byte, in every file that has it, but for what algos/README.md lists as its own.
LOG_STD_MIN, LOG_STD_MAX = math.log(1e-5), math.log(10.0)  # WSRL's (wsrl/networks/actor_critic_nets.py)
LAYERNORM_EPS = 1e-6  # flax's (torch's default 1e-5 shifts the small-init last hidden layer's output)


def small_orthogonal_(weight: torch.Tensor, bias: torch.Tensor, gain: float) -> None:
    """WSRL's kernel_scale_final (wsrl/networks/mlp.py): a last hidden layer orthogonal with a small gain and
    a zero bias; weight [out, in] of an nn.Linear or [M, in, out] of an ensemble (one matrix per member)."""
    with torch.no_grad():
        for matrix in weight if weight.dim() == 3 else [weight]:
            nn.init.orthogonal_(matrix, gain=gain)
        bias.zero_()


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: MLP (LayerNorm unless layernorm=False, ReLU) -> mean and log-std, the
    log-std a head on the MLP (std_parameterization "exp") or one parameter per action dimension ("uniform")
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], layernorm: bool = True,
                 std_parameterization: str = "exp", kernel_scale_final: float | None = None):
        super().__init__()
        layers, d = [], obs_dim
        for h in hidden:
            norm = [nn.LayerNorm(h, eps=LAYERNORM_EPS)] if layernorm else []
            layers += [nn.Linear(d, h), *norm, nn.ReLU()]
            d = h
        if kernel_scale_final is not None and hidden:
            last_hidden = layers[-3] if layernorm else layers[-2]
            small_orthogonal_(last_hidden.weight, last_hidden.bias, kernel_scale_final)
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(d, act_dim)
        self.state_dependent_std = std_parameterization == "exp"
        state_dependent = self.state_dependent_std
        self.log_std = nn.Linear(d, act_dim) if state_dependent else nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        mean = self.mean(h)
        log_std = self.log_std(h) if self.state_dependent_std else self.log_std.expand(mean.shape)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, num_samples: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised actions and their log-probabilities: [B, (n,) A] and [B, (n)]."""
        return self.sample_from(*self(obs), num_samples)

    @staticmethod
    def sample_from(mean: torch.Tensor, log_std: torch.Tensor,
                    num_samples: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if num_samples is not None:
            mean, log_std = (x.unsqueeze(1).expand(-1, num_samples, -1) for x in (mean, log_std))
        # randn of the shape (not randn_like of an expanded tensor): compiled code draws the same numbers
        eps = torch.randn(mean.shape, device=mean.device, dtype=mean.dtype)
        pre_tanh = mean + log_std.exp() * eps
        # log N(pre_tanh) - log |d tanh / d pre_tanh|, the latter as 2 (log 2 - u - softplus(-2u)): stable
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
        return torch.tanh(pre_tanh), log_prob

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        return torch.tanh(self(obs)[0]) if deterministic else self.sample(obs)[0]


class CriticEnsemble(nn.Module):
    """num_critics Q-networks on concat(s, a). The hidden layers are each member's own, held as stacked
    weights (one batched matmul per layer), each with LayerNorm (a per-member scale and shift, unless
    layernorm=False) and ReLU; the output layer is one for all members, as in WSRL, whose ensemblize vmaps
    only the hidden MLP and whose Critic's Dense(1) sits outside it (wsrl/networks/actor_critic_nets.py)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], num_critics: int, layernorm: bool = True,
                 kernel_scale_final: float | None = None):
        super().__init__()
        sizes = (in_dim, *hidden)
        self.num_critics = num_critics
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # the nn.Linear default, per member
            weight = torch.empty(num_critics, fan_in, fan_out).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(torch.empty(num_critics, 1, fan_out).uniform_(-bound, bound)))
        if kernel_scale_final is not None and hidden:
            small_orthogonal_(self.weights[-1], self.biases[-1], kernel_scale_final)
        normed = [h for h in hidden if layernorm]
        self.norm_scales = nn.ParameterList([nn.Parameter(torch.ones(num_critics, 1, h)) for h in normed])
        self.norm_shifts = nn.ParameterList([nn.Parameter(torch.zeros(num_critics, 1, h)) for h in normed])
        self.head = nn.Linear(sizes[-1], 1)  # shared by all members

    def forward(self, obs: torch.Tensor, action: torch.Tensor, members: torch.Tensor | None = None,
                detach_params: bool = False) -> torch.Tensor:
        """Q of the selected members (all by default) on the same N pairs, obs [N, o], action [N, a]: [M, N];
        detach_params: gradients reach the inputs only (the actor loss needs dQ/da, not dQ/dtheta)."""
        def use(param: torch.Tensor, stacked: bool = True) -> torch.Tensor:  # the members', maybe detached
            param = param[members] if stacked and members is not None else param
            return param.detach() if detach_params else param

        x = torch.cat([obs, action], -1)
        num_members = self.num_critics if members is None else len(members)
        x = x.unsqueeze(0).expand(num_members, *x.shape)  # [M, N, in]
        for k, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(use(bias), x, use(weight))  # [M, N, hidden]
            if k < len(self.norm_scales):
                x = F.layer_norm(x, x.shape[-1:], eps=LAYERNORM_EPS)
                x = torch.addcmul(use(self.norm_shifts[k]), x, use(self.norm_scales[k])).relu_()
            else:  # a hidden layer without LayerNorm
                x = x.relu_()
        head_weight, head_bias = use(self.head.weight, stacked=False), use(self.head.bias, stacked=False)
        return F.linear(x, head_weight, head_bias).squeeze(-1)

    def forward_actions(self, obs: torch.Tensor, actions: torch.Tensor,
                        members: torch.Tensor | None = None) -> torch.Tensor:
        """Q of the selected members on each state with each of its n actions: obs [B, o], actions [B, n, a]
        -> [M, B, n]."""
        batch_size, n, act_dim = actions.shape
        obs = obs.repeat_interleave(n, 0) if n > 1 else obs
        return self(obs, actions.reshape(batch_size * n, act_dim), members).view(-1, batch_size, n)


@dataclass
class Agent:
    actor: Actor
    critic: CriticEnsemble
    target_critic: CriticEnsemble
    temperature_param: torch.Tensor  # softplus of it: the entropy temperature (WSRL's GeqLagrangeMultiplier)
    cql_multiplier_param: torch.Tensor  # softplus of it: the CQL gap's Lagrange multiplier (--cql-lagrange)
    actor_optimizer: torch.optim.Optimizer
    critic_optimizer: torch.optim.Optimizer
    temperature_optimizer: torch.optim.Optimizer
    multiplier_optimizer: torch.optim.Optimizer

    def modules(self) -> dict[str, object]:
        """Everything a checkpoint stores."""
        return {k: getattr(self, k) for k in (
            "actor", "critic", "target_critic", "actor_optimizer", "critic_optimizer",
            "temperature_optimizer", "multiplier_optimizer")}


def make_agent(args: Args, obs_dim: int, act_dim: int, device: torch.device) -> Agent:
    actor = Actor(obs_dim, act_dim, args.actor_hidden, args.actor_layernorm, args.std_parameterization,
                  args.kernel_scale_final).to(device)
    critic, target_critic = (CriticEnsemble(obs_dim + act_dim, args.critic_hidden, args.num_critics,
                                            args.critic_layernorm, kernel_scale_final=args.kernel_scale_final)
                             .to(device) for _ in range(2))
    target_critic.load_state_dict(critic.state_dict())
    target_critic.requires_grad_(False)
    # softplus^-1 of the initial values: WSRL's temperature_init and cql_alpha_lagrange_init 1.0 under its
    # softplus parameterisation of both (wsrl/networks/lagrange.py)
    temperature_param = torch.tensor(math.log(math.expm1(args.init_temperature)), device=device,
                                     requires_grad=True)
    cql_multiplier_param = torch.tensor(math.log(math.e - 1.0), device=device, requires_grad=True)
    # a CUDA graph replays the optimiser step too: Adam must then keep its step count on the device
    capturable = device.type == "cuda" and args.compile and args.compile_mode == "reduce-overhead"
    return Agent(
        actor, critic, target_critic, temperature_param, cql_multiplier_param,
        torch.optim.Adam(actor.parameters(), lr=args.actor_lr, foreach=True, capturable=capturable),
        torch.optim.Adam(critic.parameters(), lr=args.critic_lr, foreach=True, capturable=capturable),
        torch.optim.Adam([temperature_param], lr=args.temperature_lr, capturable=capturable),
        torch.optim.Adam([cql_multiplier_param], lr=args.cql_multiplier_lr, capturable=capturable),
    )


# ---- algorithm ----
# The method: its losses and update steps (CQL's here are shared by the CQL family; algos/README.md). An
# update follows WSRL's (wsrl/agents/sac.py, cql.py, common/common.py): each loss draws its own random numbers
# and every gradient is taken at the parameters before the update; online at --utd > 1, one batch of utd
# minibatches takes utd critic steps, then actor, temperature and multiplier take one step on the whole batch.
def random_members(num_critics: int, k: int, device: torch.device) -> torch.Tensor | None:
    """k members drawn at random with replacement, as WSRL's critic_subsample_size (jax.random.randint); None
    (all members, nothing drawn) when k >= num_critics, as WSRL without subsampling (2 critics)."""
    return torch.randint(num_critics, (k,), device=device) if k < num_critics else None


def backup_actions(args: Args) -> int:
    """Policy samples per next state in the TD target and the temperature's entropy estimate: cql_n_actions
    with the max-target backup, else one (WSRL's _compute_next_actions)."""
    return args.cql_n_actions if args.max_target_backup else 1


def td_loss(agent: Agent, batch: dict[str, torch.Tensor], q_data: torch.Tensor, args: Args) -> torch.Tensor:
    """Squared TD error of every member (q_data [E, B]) against r + gamma (1 - d) min over 2 random target
    members, at policy samples of its own at s' (the max over them: the max-target backup). No entropy in the
    target (protocol §5)."""
    with torch.no_grad():
        next_actions = agent.actor.sample(batch["next_obs"], backup_actions(args))[0]  # [B, n, A]
        members = random_members(args.num_critics, 2, q_data.device)
        next_q = agent.target_critic.forward_actions(batch["next_obs"], next_actions, members)  # [2, B, n]
        next_q = next_q.min(0).values.max(-1).values  # [B]
        target = batch["rewards"] + args.gamma * (1.0 - batch["terminals"]) * next_q  # [B]
    return (q_data - target).pow(2).mean()  # the mean over members and batch, as WSRL's critic_loss_fn


def cql_gap(agent: Agent, batch: dict[str, torch.Tensor], q_data: torch.Tensor,
            args: Args) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per-member CQL gap logsumexp_a Q(s, a) - Q(s, a_data) on 2 random members, [2] (Eq. 2.1), and its logs:
    the logsumexp over n uniform actions and n policy samples at s and at s' each, all drawn here, on the 2
    drawn members only. q_data [E, B]."""
    obs, (batch_size, act_dim), n = batch["obs"], batch["actions"].shape, args.cql_n_actions
    uniform = torch.rand(batch_size, n, act_dim, device=obs.device) * 2 - 1
    with torch.no_grad():
        current_actions, current_log_probs = agent.actor.sample(obs, n)  # [B, n, A], [B, n]
        next_actions, next_log_probs = agent.actor.sample(batch["next_obs"], n)
    members = random_members(args.num_critics, 2, obs.device)
    # q: [2, B, 3n]
    q = agent.critic.forward_actions(obs, torch.cat([uniform, current_actions, next_actions], 1), members)
    q_uniform, q_current, q_next = q.split(n, -1)  # each [2, B, n]
    q_data_members = q_data if members is None else q_data[members]  # [2, B]
    if args.cql_importance_sample:  # divide by each sample's density: uniform 0.5^A, the policy's pi(a|s)
        logits = torch.cat([q_uniform + act_dim * math.log(2.0), q_current - current_log_probs,
                            q_next - next_log_probs], -1)
    else:  # Q(s, a_data) joins, less log(3n + 1) (WSRL's): a mean of the exponentials rather than their sum
        logits = torch.cat([q_uniform, q_current, q_next, q_data_members.unsqueeze(-1)], -1)
        logits = logits - math.log(3 * n + 1) * args.cql_temperature
    logsumexp = torch.logsumexp(logits / args.cql_temperature, -1) * args.cql_temperature  # [2, B]
    return (logsumexp - q_data_members).mean(1), {}


def cql_penalty(agent: Agent, gap: torch.Tensor, cql_alpha: float, args: Args) -> torch.Tensor:
    """alpha * the gap's mean over the drawn members, as WSRL's (wsrl/agents/cql.py, critic_loss_fn): against
    the TD loss's mean over all members, at 10 critics each drawn member's gap weighs 5 alpha times its TD
    error. With --cql-lagrange the multiplier lambda takes alpha's place (WSRL's cql_autotune_alpha): lambda
    (gap - target)."""
    if not args.cql_lagrange:
        return cql_alpha * gap.mean()
    return F.softplus(agent.cql_multiplier_param).detach() * (gap - args.cql_target_gap).mean()


def multiplier_loss(agent: Agent, batch: dict[str, torch.Tensor], args: Args) -> torch.Tensor:
    """WSRL's cql_alpha_loss_fn, the CQL multiplier lambda's loss (--cql-lagrange): -lambda (gap - target),
    the gap from draws of its own, without gradient, so that lambda rises while the gap exceeds its target."""
    with torch.no_grad():
        gap = cql_gap(agent, batch, agent.critic(batch["obs"], batch["actions"]), args)[0]
    return -F.softplus(agent.cql_multiplier_param) * (gap.mean() - args.cql_target_gap)


def critic_shift_kl(critic: CriticEnsemble, offline_critic: CriticEnsemble, obs: torch.Tensor,
                    actions: torch.Tensor, fixed_actions: torch.Tensor) -> torch.Tensor:
    """E_s KL(softmax_a Q_off(s, .) || softmax_a Q(s, .)) (thesis Eq. 3.5), gradients into Q only: the softmax
    over each state's data action and the K fixed actions, of the ensemble means of Q and Q_off. obs [B, o],
    actions [B, A], fixed_actions [K, A]."""
    batch_size, (k, act_dim) = obs.shape[0], fixed_actions.shape
    # candidates: [B, K+1, A]
    candidates = torch.cat([actions.unsqueeze(1), fixed_actions.expand(batch_size, k, act_dim)], 1)
    with torch.no_grad():
        log_p = F.log_softmax(offline_critic.forward_actions(obs, candidates).mean(0), -1)  # [B, K+1]
    log_q = F.log_softmax(critic.forward_actions(obs, candidates).mean(0), -1)
    return (log_p.exp() * (log_p - log_q)).sum(-1).mean()


def gaussian_kl(mean: torch.Tensor, log_std: torch.Tensor, mean_off: torch.Tensor,
                log_std_off: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std) || N(mean_off, std_off)) of diagonal Gaussians, summed over action dims: [B].

    Equal to the KL of the tanh-squashed policies: tanh is a bijection applied to both.
    """
    var_ratio = (2 * (log_std - log_std_off)).exp()
    mean_term = ((mean - mean_off) / log_std_off.exp()).pow(2)
    return (log_std_off - log_std + 0.5 * (var_ratio + mean_term) - 0.5).sum(-1)


def actor_loss(agent: Agent, obs: torch.Tensor, temperature: torch.Tensor, offline_actor: Actor | None = None,
               kl_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """SAC actor loss against the min over all members + beta_t KL(pi || pi_off) (Eq. 4.1; none without
    offline_actor); also the log-probs [B] and, to log, the batch-mean KL and beta_t."""
    mean, log_std = agent.actor(obs)
    actions, log_prob = agent.actor.sample_from(mean, log_std)
    q = agent.critic(obs, actions, detach_params=True).min(0).values  # [B]
    kl = torch.zeros((), device=obs.device)
    kl_weight = torch.zeros((), device=obs.device) if kl_weight is None else kl_weight
    if offline_actor is not None:
        with torch.no_grad():
            mean_off, log_std_off = offline_actor(obs)
        kl = gaussian_kl(mean, log_std, mean_off, log_std_off).mean()
    logs = {"anchor/kl": kl.detach(), "anchor/beta": kl_weight.detach()}
    return (temperature * log_prob - q).mean() + kl_weight * kl, log_prob, logs


def kl_weight_schedule(step: int, args: Args) -> float:
    """beta_t of the linear (thesis) and constant schedules; adaptive starts from beta_0 (see
    Args.kl_schedule)."""
    if args.kl_schedule == "constant":
        return args.beta0
    if args.kl_schedule == "linear":
        return args.beta0 * max(1.0 - step / args.t_kl, 0.0)
    return args.beta0 if step < args.t_kl else 0.0


def adaptive_kl_weight(kl_weight: torch.Tensor, kl: torch.Tensor, step: int, args: Args) -> torch.Tensor:
    """Dual ascent on beta toward KL = budget_t, budget_t = kl_budget0 (1 + t / T_KL); beta = 0 after T_KL."""
    if step >= args.t_kl:
        return torch.zeros_like(kl_weight)
    budget = args.kl_budget0 * (1.0 + step / args.t_kl)
    return (kl_weight + args.kl_dual_lr * (kl - budget)).clamp(min=0.0)


def temperature_loss(agent: Agent, next_obs: torch.Tensor, num_samples: int,
                     target_entropy: float) -> torch.Tensor:
    """WSRL's temperature_loss_fn: softplus(param) (H - target entropy), H estimated from policy samples of
    its own at s' (as many per state as the TD target takes)."""
    with torch.no_grad():
        log_prob = agent.actor.sample(next_obs, num_samples)[1]  # [B, n]
    return F.softplus(agent.temperature_param) * (-log_prob.mean() - target_entropy)


def critic_objective(agent: Agent, batch: dict[str, torch.Tensor], cql_alpha: float, args: Args,
                     critic_shift: tuple | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The critic's loss: TD, the CQL penalty (cql_alpha > 0) and Eq. 3.5's penalty (critic_shift: (Q_off,
    fixed actions), online with --critic-shift-alpha > 0); also its parts, detached."""
    q_data = agent.critic(batch["obs"], batch["actions"])  # [E, B]
    critic_td = td_loss(agent, batch, q_data, args)
    gap = penalty = shift = torch.zeros((), device=q_data.device)
    gap_logs = {}
    if cql_alpha > 0:
        gap, gap_logs = cql_gap(agent, batch, q_data, args)
        penalty = cql_penalty(agent, gap, cql_alpha, args)
    if critic_shift is not None:
        shift = critic_shift_kl(agent.critic, critic_shift[0], batch["obs"], batch["actions"],
                                critic_shift[1])
    return critic_td + penalty + args.critic_shift_alpha * shift, {
        "losses/critic_td": critic_td.detach(), "losses/cql_gap": gap.detach().mean(),
        "losses/cql_penalty": penalty.detach(), "losses/critic_shift": shift.detach(),
        "losses/q_data": q_data.detach().mean(), **gap_logs}


def actor_objective(agent: Agent, batch: dict[str, torch.Tensor], cql_alpha: float, args: Args,
                    **actor_terms) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The losses of actor, temperature and (with --cql-lagrange and the CQL term on) CQL multiplier, summed:
    each reaches its own parameters only (the actor's sees critic and temperature detached, the others the
    actor's samples without gradient). actor_terms: the method's own terms of the actor loss."""
    temperature = F.softplus(agent.temperature_param).detach()
    policy_loss, log_prob, logs = actor_loss(agent, batch["obs"], temperature, **actor_terms)
    alpha_loss = temperature_loss(agent, batch["next_obs"], backup_actions(args),
                                  -float(batch["actions"].shape[-1]))
    total = policy_loss + alpha_loss
    if args.cql_lagrange and cql_alpha > 0:
        total = total + multiplier_loss(agent, batch, args)
    return total, {"losses/actor": policy_loss.detach(), "losses/temperature": alpha_loss.detach(),
                   "charts/temperature": temperature, "charts/entropy": -log_prob.detach().mean(), **logs}


def optimizer_step(loss: torch.Tensor, optimizers: list[torch.optim.Optimizer],
                   idle: tuple[torch.optim.Optimizer, ...] = ()) -> None:
    """loss's gradients through optimizers; the idle ones step on zero gradients, as every optimizer of WSRL's
    agent does in an update of some networks only (its other losses are 0.0): Adam's momentum still moves
    them."""
    for optimizer in (*optimizers, *idle):
        optimizer.zero_grad(set_to_none=True)
    loss.backward()
    for optimizer in optimizers:
        optimizer.step()
    for optimizer in idle:
        for group in optimizer.param_groups:
            for p in group["params"]:
                p.grad = torch.zeros_like(p)
        optimizer.step()


def soft_update(agent: Agent, tau: float) -> None:
    with torch.no_grad():
        torch._foreach_lerp_(list(agent.target_critic.parameters()), list(agent.critic.parameters()), tau)


def update_step(agent: Agent, batch: dict[str, torch.Tensor], cql_alpha: float, args: Args,
                critic_shift: tuple | None = None, **actor_terms) -> dict[str, torch.Tensor]:
    """One update of every network, as WSRL's update: all losses at the parameters before it (the actor's loss
    sees the critic before its step), then the target's soft update. Returns detached losses (no host sync)"""
    critic_loss, critic_logs = critic_objective(agent, batch, cql_alpha, args, critic_shift)
    others_loss, others_logs = actor_objective(agent, batch, cql_alpha, args, **actor_terms)
    optimizer_step(critic_loss + others_loss, [agent.critic_optimizer, agent.actor_optimizer,
                                               agent.temperature_optimizer, agent.multiplier_optimizer])
    soft_update(agent, args.tau)
    return {**critic_logs, **others_logs}


def critic_step(agent: Agent, batch: dict[str, torch.Tensor], cql_alpha: float, args: Args,
                critic_shift: tuple | None = None,
                idle: tuple[torch.optim.Optimizer, ...] = ()) -> dict[str, torch.Tensor]:
    """A critic-only update and the target's soft update (idle: optimizers that step on zero gradients)."""
    critic_loss, logs = critic_objective(agent, batch, cql_alpha, args, critic_shift)
    optimizer_step(critic_loss, [agent.critic_optimizer], idle)
    soft_update(agent, args.tau)
    return logs


def high_utd_update_step(agent: Agent, batch: dict[str, torch.Tensor], cql_alpha: float, args: Args,
                         critic_shift: tuple | None = None, **actor_terms) -> dict[str, torch.Tensor]:
    """One online env step at --utd > 1, as WSRL's update_high_utd: the batch [utd * b] in utd disjoint
    minibatches, each a critic step (each sees the last one's critic), then one step of actor, temperature and
    multiplier on the whole batch, without a target update. As in WSRL, the optimizers a step leaves out step
    on zero gradients. Returns detached losses, the critic's averaged over the minibatches."""
    # minibatches: [utd, b]
    minibatches = {name: column.view(args.utd, -1, *column.shape[1:]) for name, column in batch.items()}
    others = (agent.actor_optimizer, agent.temperature_optimizer, agent.multiplier_optimizer)
    critic_logs = [critic_step(agent, {name: column[k] for name, column in minibatches.items()}, cql_alpha,
                               args, critic_shift, others) for k in range(args.utd)]
    others_loss, others_logs = actor_objective(agent, batch, cql_alpha, args, **actor_terms)
    optimizer_step(others_loss, list(others), (agent.critic_optimizer,))
    return {**{k: torch.stack([logs[k] for logs in critic_logs]).mean() for k in critic_logs[0]},
            **others_logs}


def set_learning_rates(agent: Agent, actor_lr: float, critic_lr: float) -> None:
    """The online phase's learning rates (--online-actor-lr / --online-critic-lr), also over a loaded
    checkpoint's (thesis Fig. 3.3)."""
    for optimizer, lr in ((agent.actor_optimizer, actor_lr), (agent.critic_optimizer, critic_lr)):
        for group in optimizer.param_groups:
            group["lr"] = lr


def critic_shift_terms(args: Args, agent: Agent, run_dir: Path, act_dim: int,
                       device: torch.device) -> tuple[CriticEnsemble, torch.Tensor] | None:
    """Eq. 3.5's fixed terms with --critic-shift-alpha > 0 (else None): Q_off, frozen, and fixed actions."""
    if args.critic_shift_alpha == 0:
        return None
    critic = copy.deepcopy(agent.critic).requires_grad_(False)  # a copy: no RNG draw, as for pi_off
    offline = torch.load(args.load_offline or run_dir / "offline.pt", map_location=device, weights_only=True)
    critic.load_state_dict(offline["agent"]["critic"])
    return critic, fixed_shift_actions(args.critic_shift_actions, act_dim, args.seed, device)


def fixed_shift_actions(num_actions: int, act_dim: int, seed: int, device: torch.device) -> torch.Tensor:
    """The uniform actions of the critic-shift softmax, drawn once by a generator of their own from the seed,
    so that neither the penalty nor the diagnostic moves the training random stream: [K, A]."""
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(num_actions, act_dim, generator=generator) * 2 - 1).to(device)


# ---- replay and evaluation ----
# Shared: the same, byte for byte, in every file that has it, but for what algos/README.md lists as its own.
class ReplayBuffer:
    """Transitions as preallocated tensors on the device, one per column; batches drawn with torch.randint."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device):
        self.columns = {"obs": torch.zeros(capacity, obs_dim, device=device),
                        "actions": torch.zeros(capacity, act_dim, device=device),
                        "rewards": torch.zeros(capacity, device=device),
                        "next_obs": torch.zeros(capacity, obs_dim, device=device),
                        "terminals": torch.zeros(capacity, device=device)}
        self.size = 0

    @classmethod
    def from_offline(cls, offline: data.OfflineData, device: torch.device,
                     **extra: np.ndarray) -> "ReplayBuffer":
        """The offline dataset as a buffer; extra: more per-transition columns of the same length."""
        buffer = cls(len(offline), offline.observations.shape[1], offline.actions.shape[1], device)
        arrays = {"obs": offline.observations, "actions": offline.actions, "rewards": offline.rewards,
                  "next_obs": offline.next_observations, "terminals": offline.terminals, **extra}
        for name, array in arrays.items():
            buffer.columns[name].copy_(torch.as_tensor(array))
        buffer.size = len(offline)
        return buffer

    def add(self, **transition) -> None:
        for name, value in transition.items():
            self.columns[name][self.size] = torch.as_tensor(value)
        self.size += 1

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = torch.randint(self.size, (batch_size,), device=self.columns["obs"].device)
        return {name: column[idx] for name, column in self.columns.items()}

    def state_dict(self) -> dict:
        return {"size": self.size,
                **{name: column[: self.size].cpu() for name, column in self.columns.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.size = state["size"]
        for name, column in self.columns.items():
            column[: self.size] = state[name].to(column.device)


def mixed_batch(online_buffer: ReplayBuffer, offline_buffer: ReplayBuffer, batch_size: int,
                offline_ratio: float) -> dict[str, torch.Tensor]:
    """An online batch; with offline_ratio > 0 that share of it comes from the offline data."""
    num_offline = int(round(batch_size * offline_ratio))
    if num_offline == 0:
        return online_buffer.sample(batch_size)
    online, offline = online_buffer.sample(batch_size - num_offline), offline_buffer.sample(num_offline)
    return {k: torch.cat([online[k], offline[k]]) for k in online}


EVAL_SEED = 1_000_000  # eval episode k resets with EVAL_SEED + k: every evaluation sees the same starts
FRESH_EVAL_SEED = 2_000_000  # --eval-starts fresh: the root of the fresh starts' own stream


def policy_action(actor: Actor, obs: np.ndarray, device: torch.device,
                  deterministic: bool = False) -> np.ndarray:
    """The policy's action for one observation, sampled or (deterministic) its mean's tanh, on the host."""
    return actor.act(torch.as_tensor(obs, device=device).unsqueeze(0), deterministic)[0].cpu().numpy()


def evaluate(actor: Actor, env: data.TaskEnv | data.VectorEvalEnv, episodes: int, device: torch.device,
             seeds: list[int] | None = None) -> tuple[float, float]:
    """Mean success (the task's metric) and mean raw return of deterministic episodes, one after the other in
    this process (a TaskEnv) or --eval-envs at once in worker processes (a VectorEvalEnv: the actor is still
    asked for one env's action at a time, so episode for episode the results are the same)."""
    seeds = [EVAL_SEED + k for k in range(episodes)] if seeds is None else seeds
    results = env.run_episodes(lambda obs: policy_action(actor, obs, device, deterministic=True), seeds)
    return float(np.mean([r[0] for r in results])), float(np.mean([r[1] for r in results]))


def evaluations(args: Args, actor: Actor, env: data.TaskEnv | data.VectorEvalEnv, phase: str, step: int,
                device: torch.device) -> tuple[float, float, float, float]:
    """One evaluation under --eval-starts: (success, return) on the fixed starts, then on fresh ones, NaN for
    a kind not played. The fresh starts are new at every evaluation, as WSRL's eval env, seeded once per run,
    draws them; here each episode's reset seed comes from a stream of their own keyed by (--seed, phase,
    step), so that a resumed run plays the same episodes and nothing of training's random streams is drawn."""
    episodes = args.eval_episodes
    fixed = (math.nan, math.nan) if args.eval_starts == "fresh" else evaluate(actor, env, episodes, device)
    if args.eval_starts == "fixed":
        return (*fixed, math.nan, math.nan)
    stream = np.random.SeedSequence([FRESH_EVAL_SEED, args.seed, int(phase == "online"), step])
    return (*fixed, *evaluate(actor, env, episodes, device, stream.generate_state(episodes).tolist()))


def episode_seed(args: Args, episode: int) -> int:
    """Online episode k resets with a seed of its own, so a resumed run meets the same episodes."""
    return args.seed * 100_003 + episode


# ---- main ----
# The method's loop, top to bottom: its lines that differ from cql.py's are the method.
def main(args: Args) -> Path:
    check_flags(args)  # a bad flag is refused before anything loads
    device = torch_device(args)
    run_dir = check_run_dir(args)  # one that cannot be written, or holds another run, is refused now too
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    # task and data (a --load-offline checkpoint is read first: a wrong file is refused before the data loads)
    offline_checkpoint = load_offline_checkpoint(args.load_offline, STARTS_FROM)  # None without one
    offline = data.load_dataset(args.env, args.dataset)  # missing or malformed: a one-line DatasetError
    env, eval_env = data.make_envs(args, offline.layout, torch.get_num_threads())
    obs_dim, act_dim = env.observation_dim, env.action_dim
    offline_buffer = ReplayBuffer.from_offline(offline, device)
    print(f"[{ALGO}] {args.env}: {len(offline)} offline transitions from {offline.source}, obs {obs_dim}, "
          f"act {act_dim}, device {device}, run dir {run_dir}", flush=True)

    # the agent and its update (compiled with --compile)
    agent = make_agent(args, obs_dim, act_dim, device)
    update = compiled(update_step, args)
    # online at --utd > 1, WSRL's high-UTD update: a critic step per minibatch, then one actor step
    online_update = update if args.utd == 1 else compiled(high_utd_update_step, args)
    online_buffer = ReplayBuffer(args.online_steps, obs_dim, act_dim, device)
    # the run (its state, logger, checkpoints): a new one, or where --resume left off
    run = Run(args, run_dir, agent, online_buffer, offline_checkpoint, device, env, eval_env)
    if run.state is None:  # it had finished
        return run_dir
    state = run.state

    # offline phase: CQL on the dataset
    if state["phase"] == "offline":
        while state["step"] < args.offline_steps:
            losses = update(agent, offline_buffer.sample(args.batch_size), args.alpha_off, args)
            run.updated(losses, "offline", state["step"], 1)
            state["step"] = step = state["step"] + 1
            run.log("offline", step)  # every --log-every steps, a line every 30 s
            if args.offline_eval_every and step % args.offline_eval_every == 0 and step < args.offline_steps:
                run.evaluate("offline", step)
            if args.save_offline_every and step % args.save_offline_every == 0 and step < args.offline_steps:
                run.save(f"offline_{step}.pt")  # loadable with --load-offline (Fig. 5.6)
            run.safe_point("offline", step)  # checkpoint.pt every --checkpoint-every; a SIGTERM stops here
        run.end_offline()

    # online phase: warm-up with the frozen pretrained policy, then UTD updates from the online buffer only
    set_learning_rates(agent, args.online_actor_lr or args.actor_lr, args.online_critic_lr or args.critic_lr)
    critic_shift = critic_shift_terms(args, agent, run_dir, act_dim, device)  # None: no Eq. 3.5 penalty
    # pi_off, frozen: a copy rather than a new Actor, whose initialisation would draw from the RNG that a
    # resumed run has just restored (its random stream would then depart from the uninterrupted run's)
    offline_actor = copy.deepcopy(agent.actor).requires_grad_(False)
    offline_actor.load_state_dict(torch.load(args.load_offline or run_dir / "offline.pt", map_location=device,
                                             weights_only=True)["agent"]["actor"])
    kl_weight = torch.as_tensor(state.get("kl_weight", kl_weight_schedule(state["step"], args)),
                                device=device)

    obs = env.reset(seed=episode_seed(args, state["episode"]))
    next_action = None
    while state["step"] < args.online_steps:
        step = state["step"]
        if step % args.eval_every == 0:
            run.evaluate("online", step)
        run.snapshot(step)  # --diagnostics: actor and critic at this step
        action = policy_action(agent.actor, obs, device) if next_action is None else next_action
        next_obs, reward, terminated, truncated, _ = env.step(action)
        # time-limit ends are not terminal: they are bootstrapped
        online_buffer.add(obs=obs, actions=action, rewards=reward, next_obs=next_obs,
                          terminals=float(terminated))
        obs = next_obs
        state["step"] = step = step + 1
        # --act-before-update: the next action before this step's update (on a GPU the env step overlaps it)
        acts_early = args.act_before_update and step < args.online_steps and not (terminated or truncated)
        next_action = policy_action(agent.actor, obs, device) if acts_early else None
        # one batch of utd minibatches; none before the online buffer holds it (WSRL's finetune.py)
        if step > args.warmup_steps and online_buffer.size >= args.batch_size * args.utd:
            if args.kl_schedule != "adaptive":
                kl_weight.fill_(kl_weight_schedule(step, args))
            batch = mixed_batch(online_buffer, offline_buffer, args.batch_size * args.utd, args.offline_ratio)
            losses = diagnosed(run, online_update, agent, batch, args.alpha_on, args, critic_shift,
                               offline_actor=offline_actor, kl_weight=kl_weight)
            run.updated(losses, "online", step, args.utd)
            if args.kl_schedule == "adaptive":
                kl_weight = adaptive_kl_weight(kl_weight, losses["anchor/kl"], step, args)
            state["kl_weight"] = kl_weight
        # TensorBoard and the progress line every --log-every steps, a line every 30 s between
        run.log("online", step)
        if terminated or truncated:
            state["episode"] += 1
            run.safe_point("online", step)  # checkpoint.pt past each --checkpoint-every; a SIGTERM stops here
            obs = env.reset(seed=episode_seed(args, state["episode"]))
    run.evaluate("online", state["step"])
    run.finish()
    return run_dir


# ---- run bookkeeping ----
# Not the method, byte for byte the same in every file (algos/README.md lists each file's own): flag checks, the run
# directory, resume, checkpoints, signals and logging, reached from main through a few calls and Run. Their imports:
import csv, ctypes, fcntl, io, json, re, signal, time, typing, zipfile  # noqa: E401, E402
from typing import NoReturn  # noqa: E402

import tyro  # noqa: E402

torch.serialization.add_safe_globals([torch.torch_version.TorchVersion])  # in older checkpoints; a str, as safe
DOMAIN_TESTS = {  # a numeric flag's domain, written on its type in Args: (test of one value, what a refusal says)
    "int >= 2": (lambda v: v >= 2, "a whole number >= 2"), "int >= 1": (lambda v: v >= 1, "a whole number >= 1"),
    "int >= 0": (lambda v: v >= 0, "a whole number >= 0"),
    "int in [0, 2^32)": (lambda v: 0 <= v < 2**32, "a whole number in [0, 2^32)"),
    "> 0": (lambda v: math.isfinite(v) and v > 0, "a finite number > 0"), "finite": (math.isfinite, "a finite number"),
    ">= 0": (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
    "in [0, 1]": (lambda v: 0 <= v <= 1, "in [0, 1]"), "in (0, 1]": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "in (0, 1)": (lambda v: 0 < v < 1, "in (0, 1)"), "in [0, 1)": (lambda v: 0 <= v < 1, "in [0, 1)")}
RESUME_FLAGS = {"resume", "device", "threads", "online_steps", "checkpoint_every", "log_every", "track",
                "wandb_project"}  # what --resume may change (the rest is the run: in config.json and checkpoint.pt)
RETIRED_FLAGS = ("overwrite",)  # in the config.json of runs of earlier versions, ignored on --resume
HELD_LOCKS: dict[Path, object] = {}  # run directory -> its run.lock, flock-ed by this process while it lives


class NonFiniteLoss(RuntimeError):
    """A loss went NaN or inf: the run stops, saving nothing it trained after it."""


def refuse(message: str) -> NoReturn:
    """Bad input: one line on stderr and exit status 2, as tyro's; the SystemExit carries the message."""
    print(f"error: {message}", file=sys.stderr)
    refusal = SystemExit(message)
    refusal.code = 2
    raise refusal


def flag_domains() -> dict[str, str]:
    """Each numeric flag's domain (a DOMAIN_TESTS key), read from the Annotated types of Args."""
    def domain(hint) -> str | None:
        if typing.get_origin(hint) is Annotated:
            return hint.__metadata__[0]
        return next((d for d in map(domain, typing.get_args(hint)) if d), None)
    return {name: d for name, hint in typing.get_type_hints(Args, include_extras=True).items() if (d := domain(hint))}


def check_flags(args: Args) -> None:
    """Every numeric flag in its domain (each of a tuple's values; none empty), free maze cells, flags that agree."""
    for name, domain in flag_domains().items():
        value, flag, (test, allowed) = getattr(args, name), f"--{name.replace('_', '-')}", DOMAIN_TESTS[domain]
        if value == ():
            refuse(f"{flag}: needs at least one value")
        if not all(map(test, value if isinstance(value, tuple) else () if value is None else (value,))):
            refuse(f"{flag} {' '.join(map(str, value)) if isinstance(value, tuple) else value}: must be {allowed}")
    try:
        data.check_maze_cells(args.env, args.maze_start, args.maze_goal)
    except ValueError as e:
        refuse(f"--maze-start / --maze-goal: {e}")
    if args.online_steps and args.warmup_steps > args.online_steps:
        refuse(f"--warmup-steps {args.warmup_steps} exceeds --online-steps {args.online_steps}: no online update would "
               "run (equal: a run that only collects and evaluates)")
    if args.warmup_steps < args.online_steps < args.batch_size * args.utd:
        refuse(f"--online-steps {args.online_steps} is below --batch-size {args.batch_size} x --utd {args.utd}: no online "
               "update would run (updates start once the online buffer holds a batch)")


def resolve_args(argv: list[str] | None = None) -> Args:
    """The flags over the preset of --env (so --help shows the values in force); with --resume, over the run's
    config.json, parsed as flags so that tyro checks a hand edit too; only RESUME_FLAGS may differ from it."""
    argv = sys.argv[1:] if argv is None else list(argv)
    envs = [a[6:] if a.startswith("--env=") else argv[k + 1] for k, a in enumerate(argv)
            if a.startswith("--env=") or (a == "--env" and k + 1 < len(argv))]
    if (env := (envs or [Args.env])[-1]) not in data.TASKS:  # the last one, as tyro takes it
        refuse(data.unknown_task(env))
    args = parse_flags(argv, preset(env))
    if not args.resume:
        return args
    try:
        config = json.loads((Path(args.resume) / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        config = None
    if not (isinstance(config, dict) and config.get("algo") == ALGO and str(config.get("env")) in data.TASKS):
        refuse(f"--resume {args.resume}: no config.json there that a run of {ALGO}.py wrote" + (
            f" (its algo: {config['algo']})" if isinstance(config, dict) and "algo" in config else ""))
    flags = [part for k, v in config.items() if k not in ("algo", *RETIRED_FLAGS) for part in (  # None: tyro's "None"
        [f"--{'' if v else 'no-'}{k.replace('_', '-')}"] if isinstance(v, bool) else
        [f"--{k.replace('_', '-')}", *map(str, v if isinstance(v, list) else [v])])]
    saved = parse_flags(flags, preset(config["env"]), f"--resume {args.resume}: its config.json")
    resumed = parse_flags(argv, saved)  # the flags passed now, over the run's
    changed = [f"--{k.replace('_', '-')} {getattr(resumed, k)} (the run's: {getattr(saved, k)})"
               for k in sorted({f.name for f in dataclasses.fields(Args)} - RESUME_FLAGS)
               if getattr(resumed, k) != getattr(saved, k)]  # a flag newer than the run's config.json too
    if changed:
        refuse(f"--resume {args.resume} continues a run with the settings of its config.json, so {', '.join(changed)} "
               "cannot apply; start a new run with a fresh --run-dir (--help: what --resume takes)")
    return resumed


def parse_flags(argv: list[str], default: Args, where: str = "") -> Args:
    """tyro's parse, a bad flag getting tyro's own message (where: what was parsed, when not the command line), with
    --dataset files and --load-offline made absolute (not a Minari id): a --resume from elsewhere finds them."""
    try:
        args = tyro.cli(Args, default=default, args=argv, description=__doc__)
    except SystemExit as parse_error:
        if where and parse_error.code not in (0, None):
            print(f"error: {where} (tyro's message above)", file=sys.stderr)
        raise
    paths, dataset = {}, getattr(args, "dataset", None)
    if dataset and (dataset.endswith((".hdf5", ".h5", ".npy")) or ".npy," in dataset):
        paths["dataset"] = ",".join(os.path.abspath(part) for part in dataset.split(","))
    if getattr(args, "load_offline", None):
        paths["load_offline"] = os.path.abspath(args.load_offline)
    return dataclasses.replace(args, **paths)


def torch_device(args: Args) -> torch.device:
    """--device (auto: cuda when there is one); torch's CPU threads from --threads; glibc keeping freed memory."""
    keep_freed_memory()
    # torch may count more threads than the cores this process can use
    torch.set_num_threads(args.threads or max(1, min(torch.get_num_threads(), os.cpu_count() or 1)))
    threads, cores, wait_policy = torch.get_num_threads(), os.cpu_count() or 1, os.environ.get("OMP_WAIT_POLICY", "")
    if threads > 1 and wait_policy.upper() == "ACTIVE" and (busy := busy_cores()) > cores - threads + 0.5:  # spinning
        print(f"[{ALGO}] warning: other processes keep {busy:.1f} of the {cores} cores busy, and this run's {threads} "
              "threads spin when idle (OMP_WAIT_POLICY=ACTIVE): runs sharing cores slow each other down 20x or more; "
              "give each --threads C/R, or set OMP_WAIT_POLICY=PASSIVE", flush=True)
    name = args.device if args.device != "auto" else "cuda" if torch.cuda.is_available() else "cpu"
    if not re.fullmatch(r"cpu|cuda(:\d+)?", name) or name != "cpu" and int(name[5:] or 0) >= torch.cuda.device_count():
        refuse(f"--device {args.device}: not a device here (auto, cpu or cuda:N; torch sees "
               f"{torch.cuda.device_count() or 'no'} CUDA device(s) on this machine)")
    return torch.device(name)


def busy_cores(seconds: float = 0.2) -> float:
    """How many cores the machine's other processes keep busy over a moment (Linux's /proc/stat; 0 elsewhere)."""
    try:  # its first line, a moment apart: user nice system idle iowait irq softirq steal
        before = np.array(Path("/proc/stat").read_text().split()[1:9], float)
        time.sleep(seconds)
        spent = np.array(Path("/proc/stat").read_text().split()[1:9], float) - before
        return (os.cpu_count() or 1) * spent[[0, 1, 2, 5, 6]].sum() / max(spent.sum(), 1)
    except (OSError, ValueError, IndexError):
        return 0.0


def keep_freed_memory() -> None:
    """glibc's malloc keeps what an update frees for the next one, not handing it back to the OS to fault in again:
    3-20 % of an eager CPU update (tests/README.md, "Page faults"). The numbers stay the same."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl): nothing to set
        return
    if not mallopt(-3, 1 << 30):  # M_MMAP_THRESHOLD: no own mmap under 1 GiB (older glibc caps it at 32 MiB)
        mallopt(-3, 32 << 20)
    mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD: freed memory stays in the heap
    mallopt(-2, 64 << 20)  # M_TOP_PAD: the heap grows 64 MiB at a time


def compiled(update: typing.Callable, args: Args) -> typing.Callable:
    """update under torch.compile with --compile (mode --compile-mode), else update itself."""
    if not args.compile:
        return update
    # the backward recomputes a ReLU's output and mask rather than load the mask saved as bools, a slow path of
    # Inductor's CPU code: 1.2-1.8x eager on a CPU, not eager's speed (tests/README.md, "Compile, measured again")
    import torch._functorch.config as partitioner  # AOTAutograd's settings (loaded with torch.compile)
    partitioner.ban_recompute_materialized_backward = False
    partitioner.ban_recompute_used_far_apart = False
    return torch.compile(update, mode=args.compile_mode)


def write_atomic(content: bytes | str | dict, path: Path) -> None:
    """A temporary file renamed over path: a kill or a full disk leaves the last complete file."""
    if isinstance(content, dict):  # torch.save-d through memory: a full disk is the OS's "No space left on device"
        torch.save(content, buffer := io.BytesIO())
        content = buffer.getvalue()
    tmp = path.with_suffix(".tmp")
    try:
        with open(tmp, "wb" if isinstance(content, bytes) else "w") as f:
            f.write(content)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    writer = csv.DictWriter(text := io.StringIO(), fields)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(text.getvalue(), path)


def check_run_dir(args: Args) -> Path:
    """The run directory (--resume, --run-dir or a new one under runs/), checked before anything loads."""
    run_dir = Path(args.resume or args.run_dir or f"runs/{args.env}__{ALGO}__s{args.seed}__{int(time.time())}-"
                   f"{os.getpid()}")  # two started in one second differ
    if any(len(part.encode()) > 255 for part in run_dir.parts):
        refuse(f"--run-dir {str(run_dir)[:60]}...: holds a name of over 255 bytes, which no file system takes")
    if (run_dir / "run.lock").exists():
        lock_run_dir(run_dir)  # another process writing there is refused now, not after the data load
    held = sorted(p.name for p in run_dir.iterdir() if p.name != "run.lock") if run_dir.is_dir() else []
    if held and not args.resume:
        refuse(f"--run-dir {run_dir} holds files already ({', '.join(held[:3])}{' ...' if len(held) > 3 else ''}): "
               f"continue its run with --resume {run_dir}, or pass a fresh --run-dir (a run never deletes anything: "
               "rm -r it to start again)")
    if args.resume and "checkpoint.pt" not in held and (results := sorted({"final.pt", "offline.pt"} & set(held))):
        refuse(f"--resume {run_dir}: no checkpoint.pt to continue from, but the run's results are there ("
               f"{', '.join(results)}): --resume never starts a run again over them; rm -r the folder to train it anew")
    return run_dir


def lock_run_dir(run_dir: Path) -> None:
    """Makes the run directory and holds its run.lock (flock) while this process lives: a second process is refused."""
    if run_dir.resolve() in HELD_LOCKS:
        return
    run_dir.mkdir(parents=True, exist_ok=True)  # read-only, under a file, ...: the OS's error says which
    lock = open(run_dir / "run.lock", "a+")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        refuse(f"{run_dir} is being written by another process (pid {lock.read().strip() or '?'}): wait for it or "
               f"stop it, then --resume {run_dir}")
    lock.truncate(0)
    print(os.getpid(), file=lock, flush=True)
    HELD_LOCKS[run_dir.resolve()] = lock


def architecture(args: Args, obs_dim: int, act_dim: int) -> dict:
    """What a checkpoint must share with the run that loads it."""
    return {"env": args.env, "obs_dim": obs_dim, "act_dim": act_dim, "num_critics": args.num_critics,
            "critic_hidden": list(args.critic_hidden), "actor_hidden": list(args.actor_hidden),
            "critic_layernorm": args.critic_layernorm, "actor_layernorm": args.actor_layernorm,
            "std_parameterization": args.std_parameterization}


def run_identity(args: Args) -> dict:
    """The settings that make a run this one, as JSON holds them: checkpoint.pt records them for --resume to compare."""
    skip = RESUME_FLAGS | {"run_dir", *RETIRED_FLAGS}
    return json.loads(json.dumps({"algo": ALGO, **{k: v for k, v in dataclasses.asdict(args).items() if k not in skip}}))


def agent_state(agent: Agent) -> dict:
    state = {k: m.state_dict() for k, m in agent.modules().items()}
    state["temperature_param"] = agent.temperature_param.detach().cpu()
    state["cql_multiplier_param"] = agent.cql_multiplier_param.detach().cpu()
    return state


def load_agent_state(agent: Agent, state: dict) -> None:  # of a checkpoint of this architecture (restore_or_start)
    for k, m in agent.modules().items():
        m.load_state_dict(state[k])
    with torch.no_grad():
        agent.temperature_param.copy_(state["temperature_param"])
        agent.cql_multiplier_param.copy_(state["cql_multiplier_param"])


def read_checkpoint(path: Path | str, flag: str) -> dict:
    """A checkpoint read to the CPU, or a one-line refusal naming the file: damaged, not a torch archive, holding a
    pickled object (weights_only: unpickling could run code, and checkpoints are shared), NaN or inf weights."""
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()  # the first member whose CRC does not match
        if damaged is not None:  # refuse() exits: not caught below
            refuse(f"{flag} {path}: its member {damaged} fails its CRC check: damaged (a bad copy, a flipped bit)")
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # the first line of the message: no such file, a partial copy, another kind of file, ...
        unsafe = re.search(r"GLOBAL [\w.]+", str(e))  # what weights_only would not unpickle
        refuse(f"{flag} {path}: " + (f"holds a pickled object, not only tensors and plain values ({unsafe[0]}): not "
               "loaded, as unpickling it could run code" if unsafe else
               f"not a checkpoint this torch can read ({type(e).__name__}: {str(e).strip().splitlines()[0][:200]})"))
    if not isinstance(checkpoint, dict) or not all(isinstance(checkpoint.get(k), dict)
                                                   for k in ("agent", "architecture")):
        refuse(f"{flag} {path}: not a checkpoint of algos/ (no 'agent' or no 'architecture' entry)")
    bad = [f"{name}.{k}" for name, weights in checkpoint["agent"].items() for k, v in  # optimisers' moments not read
           (weights.items() if isinstance(weights, dict) else [("", weights)]) if torch.is_tensor(v)
           and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        refuse(f"{flag} {path}: {len(bad)} of the agent's tensors hold NaN or inf ({', '.join(bad[:3])}"
               f"{' ...' if len(bad) > 3 else ''}): a diverged or damaged checkpoint; give an earlier one")
    return checkpoint


def load_offline_checkpoint(path: str | None, starts_from: tuple[str, ...]) -> dict | None:
    """An offline.pt of a pretraining this file can start from (starts_from: the algorithm files that wrote it)."""
    if not path:
        return None
    checkpoint = read_checkpoint(path, "--load-offline")
    if checkpoint.get("algo") not in starts_from:
        made_by = f"{checkpoint['algo']}.py" if "algo" in checkpoint else "an older version of algos/"
        refuse(f"--load-offline {path}: pretrained by {made_by}, but {ALGO}.py starts from the pretraining of "
               f"{' or '.join(f'{a}.py' for a in starts_from)}")
    return checkpoint


def restore_or_start(args: Args, run_dir: Path, agent: Agent, online_buffer: ReplayBuffer,
                     offline_checkpoint: dict | None, expected: dict, device: torch.device) -> dict | None:
    """The run's state: from its own checkpoint.pt, else fresh (from the --load-offline agent if any); None: it had
    finished. --resume --online-steps lengthens a run. The directory is made only now: a refused start leaves none."""
    path = run_dir / "checkpoint.pt"
    checkpoint = read_checkpoint(path, "--resume") if args.resume and path.exists() else None
    for loaded, flag in ((offline_checkpoint, f"--load-offline {getattr(args, 'load_offline', None)}"),  # sac.py: none
                         (checkpoint, f"--resume {path}")):
        if loaded is not None and (mismatches := [f"{k}: checkpoint {loaded['architecture'].get(k)!r}, this run {v!r}"
                                                  for k, v in expected.items() if loaded["architecture"].get(k) != v]):
            refuse(f"{flag} does not fit this run: {'; '.join(mismatches)} (pass the matching flags)")
    lock_run_dir(run_dir)
    state = {"phase": "offline" if hasattr(args, "offline_steps") else "online", "step": 0, "episode": 0,
             "eval_rows": []}  # sac.py has no offline phase
    if checkpoint is not None:  # the run's own: a setting one side lacks (an older checkpoint's) is skipped
        saved, mine = {"algo": checkpoint.get("algo", ALGO), **(checkpoint.get("run") or {})}, run_identity(args)
        if differ := [k for k in sorted(set(saved) & set(mine)) if saved[k] != mine[k]]:
            refuse(f"--resume: {path} is another run's checkpoint than its folder's config.json says (" + "; ".join(
                f"{k}: checkpoint {saved[k]!r}, config.json {mine[k]!r}" for k in differ[:3]) + "): copied from "
                "another run, or config.json edited? put that run's own files back, or start again")
        state = checkpoint["state"]
        load_agent_state(agent, checkpoint["agent"])
        online_buffer.load_state_dict(checkpoint["online_buffer"])
        torch.set_rng_state(checkpoint["torch_rng"])
        if device.type == "cuda":
            torch.cuda.set_rng_state(checkpoint["cuda_rng"], device)
        print(f"[{ALGO}] resumed from {path}: {state['phase']} step {state['step']}", flush=True)
    elif args.resume:
        print(f"[{ALGO}] {run_dir} holds no checkpoint yet: starting from the beginning", flush=True)
    elif held := sorted(p.name for p in run_dir.iterdir() if p.name != "run.lock"):  # since check_run_dir looked
        refuse(f"--run-dir {run_dir}: another run started there meanwhile ({held[0]}); pass a fresh --run-dir")
    else:
        write_atomic(json.dumps({"algo": ALGO, **dataclasses.asdict(args)}, indent=2), run_dir / "config.json")
    config = json.loads((run_dir / "config.json").read_text()) if args.resume else {}
    if args.resume and not state.get("finished") and config["online_steps"] != args.online_steps:  # lengthened
        if args.online_steps < (reached := state["step"] if state["phase"] != "offline" else 0):
            refuse(f"--resume {run_dir} --online-steps {args.online_steps}: below the online step it reached ({reached})")
        write_atomic(json.dumps({**config, "online_steps": args.online_steps}, indent=2), run_dir / "config.json")
        print(f"[{ALGO}] --online-steps {config['online_steps']} -> {args.online_steps} (config.json updated)", flush=True)
    if checkpoint is None and offline_checkpoint is not None:
        load_agent_state(agent, offline_checkpoint["agent"])
        state.update(phase="online")
        print(f"[{ALGO}] loaded offline agent from {args.load_offline}: skipping the offline phase", flush=True)
    if state.get("finished"):
        print(f"[{ALGO}] {run_dir} already finished: nothing to resume", flush=True)
        return None
    return state


class Run:
    """Run(...) starts or resumes the run (state None: it had finished); it writes TensorBoard (W&B: --track), evals.csv
    and the progress line. A non-finite loss stops it (flags on the device, read at each log and save: no host sync
    per update). SIGTERM (Slurm's preemption), SIGUSR1 and SIGINT stop it at the next safe point (offline: after an
    update; online: at an episode's end, an env's state not being saved), checkpoint.pt written, exit 128 + signal."""

    LINE_EVERY_S = 30.0  # a progress line at least this often, so that a slow run is told from a hung one
    VOLATILITY_BETA = 0.9  # --diagnostics: the decay of the Q-update volatility's EMA (diagnosed)

    def __init__(self, args: Args, run_dir: Path, agent: Agent, online_buffer: ReplayBuffer,
                 offline_checkpoint: dict | None, device: torch.device, env: data.TaskEnv,
                 eval_env: data.TaskEnv | data.VectorEvalEnv):
        from torch.utils.tensorboard import SummaryWriter

        self.args, self.run_dir, self.agent, self.online_buffer = args, run_dir, agent, online_buffer
        self.env, self.eval_env, self.device = env, eval_env, device  # the envs are closed at the end or a stop
        self.expected = architecture(args, env.observation_dim, env.action_dim)  # what a checkpoint must share
        self.state = restore_or_start(args, run_dir, agent, online_buffer, offline_checkpoint, self.expected, device)
        if self.state is None:  # it had finished: nothing to run
            env.close()
            eval_env.close()
            return
        self.wandb = None
        if args.track:  # before the writer, so that W&B mirrors every TensorBoard scalar
            import wandb  # pip install wandb
            self.wandb = wandb.init(project=args.wandb_project, name=run_dir.name, config=dataclasses.asdict(args),
                                    dir=str(run_dir), resume="allow", id=run_dir.name, sync_tensorboard=True)
        self.writer = SummaryWriter(str(run_dir))
        if not args.resume:
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(
                f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()))
        fresh = ["fresh_success_rate", "fresh_return"] if args.eval_starts != "fixed" else []
        self.eval_fields = ["phase", "step", "success_rate", "return", *fresh, "wall_time", "train_time"]
        write_csv(run_dir / "evals.csv", self.eval_fields, self.state["eval_rows"])
        self.started, self.trained_before = time.time(), self.state.get("train_time", 0.0)  # by earlier processes
        self.updates, self.losses = 0, {}  # by this process; the last update's, until the --log-every line logs them
        self.line = (self.started, self.state["step"], 0)  # (time, step, updates) at the last progress line
        self.flags, self.loss_names = None, []  # [losses] bool on the device: non-finite since the last check
        self.since = (self.state["phase"], self.state["step"])  # where the flags were last read
        self.received = None  # the signal to stop at
        self.handlers = {s: signal.signal(s, self.stop_requested) for s in (signal.SIGTERM, signal.SIGUSR1,
                                                                             signal.SIGINT)}

    def stop_requested(self, signum: int, frame) -> None:
        if signum == signal.SIGINT and self.received == signal.SIGINT:  # a second Ctrl-C: at once, no checkpoint
            raise KeyboardInterrupt
        self.received = signum

    def train_time(self) -> float:
        """Seconds this run has trained (evaluations included), summed over its processes: a stop is not counted."""
        return self.trained_before + time.time() - self.started

    def scalars(self, values: dict, step: int) -> None:
        for k, v in values.items():
            self.writer.add_scalar(k, float(v), step)

    def evaluate(self, phase: str, step: int) -> None:
        """One evaluation: on the fixed starts and (--eval-starts fresh or both) on fresh ones; NaN: not played."""
        played = {k: v for k, v in zip(("success_rate", "return", "fresh_success_rate", "fresh_return"), evaluations(
            self.args, self.agent.actor, self.eval_env, phase, step, self.device)) if not math.isnan(v)}
        self.state["eval_rows"].append({"phase": phase, "step": step, **played, "wall_time": round(time.time(), 3),
                                        "train_time": round(self.train_time(), 3)})
        write_csv(self.run_dir / "evals.csv", self.eval_fields, self.state["eval_rows"])
        self.scalars({f"{'offline' if phase == 'offline' else 'eval'}/{k}": v for k, v in played.items()}, step)
        print(f"[{phase} {step}] eval " + "  ".join(f"{k} {v:.2f}" for k, v in played.items()), flush=True)

    def save(self, name: str) -> None:
        """checkpoint.pt: all that --resume needs (the online buffer and random streams too); another name (offline.pt,
        offline_{t}.pt, final.pt): the agent and what --load-offline checks. Never what a non-finite loss trained."""
        state, agent = self.state, self.agent
        state["train_time"] = self.train_time()  # over every process of the run (Table C.2)
        self.check_finite(state["phase"], state["step"])
        saved = {"agent": agent_state(agent), "algo": ALGO, "architecture": self.expected,
                 "torch_version": str(torch.__version__)}
        if name == "checkpoint.pt":
            device = self.online_buffer.columns["obs"].device
            saved.update(online_buffer=self.online_buffer.state_dict(), torch_rng=torch.get_rng_state(), state=state,
                         run=run_identity(self.args),
                         cuda_rng=torch.cuda.get_rng_state(device) if device.type == "cuda" else None)
        write_atomic(saved if name == "checkpoint.pt" else {**saved, "args": dataclasses.asdict(self.args)},
                     self.run_dir / name)

    def updated(self, losses: dict[str, torch.Tensor], phase: str, step: int, count: int) -> None:
        """The last update's losses, their non-finiteness flagged with no host sync."""
        if list(losses) != self.loss_names:  # another update function's losses: settle the last ones first
            self.check_finite(phase, step)
            self.loss_names = list(losses)
        bad = ~torch.isfinite(torch.stack([v.float() for v in losses.values()]))
        self.flags = bad if self.flags is None else self.flags | bad
        self.losses, self.updates = losses, self.updates + count  # count gradient steps ran

    def check_finite(self, phase: str, step: int) -> None:
        if self.flags is not None and bool(self.flags.any()):  # the host sync, once per check
            bad = [name for name, flag in zip(self.loss_names, self.flags.tolist()) if flag]
            last = self.run_dir / "checkpoint.pt"
            raise NonFiniteLoss(f"non-finite {', '.join(bad)} between {self.since[0]} step {self.since[1]} and {phase} "
                                f"step {step}; stopped without saving what it trained. Last good checkpoint: "
                                f"{last if last.exists() else 'none yet'} (continue with --resume {self.run_dir})")
        self.flags, self.since = None, (phase, step)

    def log(self, phase: str, step: int) -> None:
        """Every --log-every steps (and at the offline end): the finite check, losses to TensorBoard, the progress line
        (rates since the last one, the ETA at them: none while no update ran, a warm-up step being cheaper); between,
        the line every LINE_EVERY_S."""
        total = self.args.offline_steps if phase == "offline" else self.args.online_steps
        logged, now = step % self.args.log_every == 0 or (phase == "offline" and step == total), time.time()
        if logged:
            self.check_finite(phase, step)
            self.scalars(self.losses, step)
            if (volatility := self.losses.get("diagnostics/q_volatility")) is not None:  # --diagnostics (diagnosed)
                self.state.setdefault("diagnostics_rows", []).append({"step": step, "q_volatility": float(volatility)})
                write_csv(self.run_dir / "diagnostics.csv", ["step", "q_volatility"], self.state["diagnostics_rows"])
            self.losses = {}
        if logged or now - self.line[0] >= self.LINE_EVERY_S:
            seconds, steps, updates = max(now - self.line[0], 1e-9), step - self.line[1], self.updates - self.line[2]
            rates = {"charts/updates_per_s": updates / seconds,
                     "charts/env_steps_per_s": steps / seconds if phase == "online" else 0.0}
            eta = f"{(total - step) * seconds / steps / 60:.1f} min" if updates and steps else "? (no update timed yet)"
            if logged:
                self.scalars(rates, step)
            print(f"[{phase} {step}/{total}] {rates['charts/updates_per_s']:.1f} updates/s  "
                  f"{rates['charts/env_steps_per_s']:.1f} env steps/s  ETA {eta}", flush=True)
            self.line = (now, step, self.updates)

    def snapshot(self, step: int) -> None:
        """--diagnostics: actor and critic at online step t (Q_t, pi_t of SQOR / SQOG in plots/diagnostics.py)."""
        if self.args.diagnostics and step % self.args.snapshot_every == 0 and step <= self.args.snapshot_until:
            (self.run_dir / "diagnostics").mkdir(exist_ok=True)
            write_atomic({"step": step, "actor": self.agent.actor.state_dict(), "critic": self.agent.critic.state_dict()},
                         self.run_dir / "diagnostics" / f"step_{step}.pt")

    def safe_point(self, phase: str, step: int) -> None:
        """checkpoint.pt every --checkpoint-every steps (online: at the episode end past it); on a signal, and exit."""
        every, state = self.args.checkpoint_every, self.state
        if phase == "offline" and step % every == 0 and step < self.args.offline_steps:
            self.save("checkpoint.pt")
        if phase == "online" and step // every > state.get("checkpointed", 0) // every:
            state["checkpointed"] = step
            self.save("checkpoint.pt")
        if self.received is not None:
            self.save("checkpoint.pt")
            print(f"[{ALGO}] {signal.Signals(self.received).name}: stopped at {phase} step {step} with checkpoint.pt "
                  f"saved; continue with --resume {self.run_dir}", flush=True)
            self.close()
            raise SystemExit(128 + self.received)

    def end_offline(self) -> None:  # offline.pt, then the online phase's start in checkpoint.pt
        self.save("offline.pt")
        self.state.update(phase="online", step=0, episode=0)
        self.save("checkpoint.pt")
        self.line = (self.line[0], 0, self.updates)

    def finish(self) -> None:  # final.pt, and checkpoint.pt marked finished: a --resume has nothing to do
        self.save("final.pt")
        self.state["finished"] = True
        self.save("checkpoint.pt")
        self.close()

    def close(self) -> None:
        for opened in (self.writer, self.env, self.eval_env):
            opened.close()
        if self.wandb:
            self.wandb.finish()
        for signum, handler in self.handlers.items():  # the handlers from before the run
            signal.signal(signum, handler)
        self.handlers = {}


def diagnosed(run: Run, update, agent: Agent, batch: dict[str, torch.Tensor], *rest, **keywords):
    """update(...), and with --diagnostics (thesis §3.3) the Q-update volatility on its own batch, which only the loop
    sees: m_t = 0.9 m_(t-1) + 0.1 mean_batch (Q_(t+1) - Q_t)^2 (Q: the ensemble mean), kept in the run's state and
    returned with the losses as sqrt(m_t / (1 - 0.9^t)). No random draw or host sync."""
    if not run.args.diagnostics:
        return update(agent, batch, *rest, **keywords)
    with torch.no_grad():
        q_before = agent.critic(batch["obs"], batch["actions"]).mean(0)  # [B]
    losses = update(agent, batch, *rest, **keywords)
    state, beta = run.state, run.VOLATILITY_BETA
    with torch.no_grad():
        change = (agent.critic(batch["obs"], batch["actions"]).mean(0) - q_before).pow(2).mean()
        ema = state["volatility_ema"] = state.get("volatility_ema", torch.zeros(())).to(change.device)  # resumes
        ema.mul_(beta).add_((1 - beta) * change)
    updates = state["volatility_updates"] = state.get("volatility_updates", 0) + 1
    return {**losses, "diagnostics/q_volatility": (ema / (1 - beta ** updates)).sqrt()}


if __name__ == "__main__":
    try:
        main(resolve_args())
    except (data.DatasetError, NonFiniteLoss) as e:  # a missing or malformed dataset (bad input: 2), a diverged run (1)
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2 if isinstance(e, data.DatasetError) else 1)
    except KeyboardInterrupt:  # Ctrl-C before the run started, or twice: stopped with no checkpoint written now
        print("error: interrupted (Ctrl-C); --resume continues from the last checkpoint, if any", file=sys.stderr)
        raise SystemExit(130)
