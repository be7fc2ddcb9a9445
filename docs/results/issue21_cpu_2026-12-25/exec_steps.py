"""Score one checkpoint at several executed-action counts (stateless policy, MJX, DP seeds)."""

import json
import sys
import time

import jax

from uva_jax.envs import samplers
from uva_jax.envs.pusht import make_pusht
from uva_jax.evaluation.backends import MJXBackend
from uva_jax.evaluation.runner import RunnerConfig, evaluate
from uva_jax.serving.policy import Policy

ck, n_exec, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
pol = Policy.from_checkpoint(ck, n_action_steps=n_exec)
seeds = list(range(100000, 100050))
init = samplers.states_for_seeds(seeds, "dp_legacy")
backend = MJXBackend(make_pusht("pusht"))
rc = RunnerConfig(
    n_obs_steps=pol.n_obs_steps, n_action_steps=pol.n_action_steps, max_steps=300, n_video=0, progress=False
)
t = time.time()
res = evaluate(backend, pol.runner_policy(), None, init, jax.random.key(0), seeds=seeds, config=rc)
s = res.summary()
s["n_exec"] = n_exec
s["seconds"] = time.time() - t
s["checkpoint"] = ck
print(json.dumps({k: s[k] for k in ("n_exec", "mean_score", "mean_score_ci95", "success_rate", "seconds")}))
json.dump(s, open(out, "w"), default=str)
