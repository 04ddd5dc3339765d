#!/usr/bin/env python3
"""Stable-Baselines3's SAC update, replayed: the fixture that holds cspr's learner to SB3's.

Builds SB3's SAC exactly as scripts/sb3-peer.py does for a cspr config (the peer the walls and free
runs of docs/REPRODUCTION.md were compared with), then runs SB3's own `SAC.train` for --updates
gradient steps on given batches with given policy noise: the replay buffer's `sample` returns the
fixture's batches and `torch.distributions.Normal.rsample` the fixture's standard-normal draws
(SB3 samples the policy at the batch's observations first, then at its next observations, as
cspr's `Learner::update_with_noise` takes them). It does so twice from the same seeded start: SB3
as it is, and SB3 with the 1e-6 of its log(1 - tanh(u)^2 + 1e-6) set to 0, which is cspr's exact
log-det. It writes SB3's initial networks, the batches, the noise, and for each of the two runs
SB3's losses at every update and its networks after the last, all in cspr's checkpoint names and
layouts, to a JSON file that `tests/sac_learner.rs` replays through cspr's learner.

Usage (the shipped fixture; about 15 s):
    python3 scripts/sb3-update-parity.py --out tests/data/sb3_sac_updates.json
Requirements: scripts/sb3-peer-requirements.txt.

The networks are small (--set overrides of the config, recorded in the file) so that the fixture
stays small; everything else is the config's: learning rates, Adam, gamma, tau, temperature and
its target, log-std bounds. Batches are uniform in [-1, 1] with one row in five terminated.
"""
import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from cspr_env import load_config, load_sb3_peer  # noqa: E402

SMALL = ["sac.actor_hidden=[16, 16]", "sac.critic_hidden=[16, 12]"]


def linears(seq):
    import torch as th
    return [m for m in seq if isinstance(m, th.nn.Linear)]


def tensor(a):
    a = np.asarray(a, dtype=np.float32)
    # Each value as the shortest decimal that reads back as the same f32.
    return {"shape": list(a.shape), "data": [float(np.format_float_scientific(x, unique=True)) for x in a.ravel()]}


def cspr_state(model):
    """SB3's networks in cspr's names and layouts: weights [members, in, out], biases [members, 1, out];
    the actor's last layer is [mean | log_std] in one matmul."""
    def np_(t):
        return t.detach().cpu().numpy().astype(np.float32)

    out = {}
    actor = model.actor
    layers = [(np_(l.weight), np_(l.bias)) for l in linears(actor.latent_pi)]
    layers.append((np.concatenate([np_(actor.mu.weight), np_(actor.log_std.weight)], 0),
                   np.concatenate([np_(actor.mu.bias), np_(actor.log_std.bias)], 0)))
    for l, (w, b) in enumerate(layers):
        out[f"actor.fc{l}.weight"] = tensor(w.T[None])
        out[f"actor.fc{l}.bias"] = tensor(b[None, None])
    for prefix, critic in (("critic", model.critic), ("critic_target", model.critic_target)):
        nets = [linears(q) for q in critic.q_networks]
        for l in range(len(nets[0])):
            out[f"{prefix}.fc{l}.weight"] = tensor(np.stack([np_(n[l].weight).T for n in nets]))
            out[f"{prefix}.fc{l}.bias"] = tensor(np.stack([np_(n[l].bias)[None] for n in nets]))
    out["log_alpha"] = tensor(np_(model.log_ent_coef).reshape(1))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/paper-r3.toml")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE over the config (after the small networks)")
    ap.add_argument("--seed", type=int, default=0, help="SB3's initial networks and the batches")
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import torch as th
    import stable_baselines3
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    th.set_num_threads(1)
    peer = load_sb3_peer()
    sets = SMALL + args.set
    cfg = load_config(args.config, sets)

    def build(log_det_epsilon):
        model = peer.build_model(cfg, peer.make_gym_env(cfg, args.seed), args.seed, "cpu")
        model.set_logger(Logger(folder=None, output_formats=[]))
        if log_det_epsilon is not None:
            model.actor.action_dist.epsilon = log_det_epsilon
        return model

    model = build(None)
    obs_dim = model.observation_space.shape[0]
    act_dim = model.action_space.shape[0]
    b = args.batch
    rng = np.random.default_rng(args.seed)
    inputs = []
    for _ in range(args.updates):
        batch = {
            "obs": rng.uniform(-1, 1, (b, obs_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (b, act_dim)).astype(np.float32),
            "reward": rng.uniform(-1, 1, b).astype(np.float32),
            "next_obs": rng.uniform(-1, 1, (b, obs_dim)).astype(np.float32),
            "terminated": (rng.uniform(0, 1, b) < 0.2).astype(np.float32),
        }
        inputs.append((batch, [rng.standard_normal((b, act_dim)).astype(np.float32) for _ in range(2)]))

    def train(model):
        """SB3's own SAC.train (not the peer's wrapper), one gradient step per batch; its losses."""
        losses = []
        for batch, noise in inputs:
            queue = list(noise)

            def rsample(self, sample_shape=th.Size()):
                eps = th.as_tensor(queue.pop(0))
                assert tuple(eps.shape) == tuple(self.loc.shape), (eps.shape, self.loc.shape)
                return self.loc + eps * self.scale  # torch's own expression

            def sample(batch_size, env=None):
                t = {k: th.as_tensor(v) for k, v in batch.items()}
                return ReplayBufferSamples(t["obs"], t["action"], t["next_obs"], t["terminated"][:, None], t["reward"][:, None])

            model.replay_buffer.sample = sample
            original = th.distributions.Normal.rsample
            th.distributions.Normal.rsample = rsample
            try:
                SAC.train(model, gradient_steps=1, batch_size=b)
            finally:
                th.distributions.Normal.rsample = original
            assert not queue, "SB3 drew the policy noise a different number of times"
            v = model.logger.name_to_value
            losses.append({k: float(v["train/" + sb3]) for k, sb3 in
                           (("critic_loss", "critic_loss"), ("actor_loss", "actor_loss"), ("alpha", "ent_coef"), ("alpha_loss", "ent_coef_loss"))})
            model.logger.dump()
        return losses

    initial = cspr_state(model)
    runs = {}
    for name, model_ in (("sb3", model), ("sb3_exact_log_det", build(0.0))):
        assert cspr_state(model_) == initial, "SB3's seeded initialisation differs between two builds"
        runs[name] = {"log_det_epsilon": model_.actor.action_dist.epsilon, "losses": train(model_), "final": cspr_state(model_)}

    doc = {
        "generated_by": "python3 scripts/sb3-update-parity.py " + " ".join(sys.argv[1:]),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": th.__version__,
        "config": args.config,
        "sets": sets,
        "seed": args.seed,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "initial": initial,
        "inputs": [{**{k: tensor(a) for k, a in batch.items()}, "eps_pi": tensor(noise[0]), "eps_next": tensor(noise[1])}
                   for batch, noise in inputs],
        # "sb3": SB3 as it is; "sb3_exact_log_det": the same with SB3's 1e-6 in its log-det set to 0, cspr's form.
        "runs": runs,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, separators=(",", ":"))
        f.write("\n")
    os.replace(tmp, args.out)
    print(f"[sb3-update-parity] {args.updates} updates of batch {b}, twice; wrote {args.out} ({os.path.getsize(args.out)} bytes)")

if __name__ == "__main__":
    main()
