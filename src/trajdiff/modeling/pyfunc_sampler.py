"""The registered models' pyfunc wrapper as MLflow "models from code": MLflow logs this file, not a pickle.

tracking.register_model passes this file's path as python_model; loading the model runs it, and it sets the
model to CandidateSampler, which reads the logged .pt weights.
"""

import mlflow
import mlflow.pyfunc

from trajdiff.infra.tracking import PYFUNC_ARTIFACT


class CandidateSampler(mlflow.pyfunc.PythonModel):
    """predict(problem parameters) -> candidate solutions, from a train-stage model file.

    Input: a DataFrame with one row per problem instance, columns p0..p{P-1} (physical parameters,
    the order of data/<problem>/problems.parquet). Params: n_samples (per row), seed, guidance (CFG w).
    Output: a DataFrame with columns row, sample_idx and x0..x{D-1} (physical units).
    """

    def load_context(self, context):
        from trajdiff.diffusion.checkpoint import load_checkpoint
        from trajdiff.modeling.models import load_trained
        from trajdiff.problems import get_problem

        path = context.artifacts[PYFUNC_ARTIFACT]
        config = load_checkpoint(path)["config"]
        self.problem = get_problem(config["problem"], **config["problem_options"])
        self.model, self.schedule, self.norm, self.config = load_trained(path, self.problem, use_ema=True)

    def predict(self, context, model_input, params=None):
        import numpy as np
        import pandas as pd
        import torch

        from trajdiff.infra.config import SamplingParams
        from trajdiff.modeling.sampler import model_samples

        params = {"n_samples": 10, "seed": 0, "guidance": 4.0, **(params or {})}
        p = np.asarray(model_input[[f"p{i}" for i in range(self.problem.param_dim)]], dtype=float)
        n = int(params["n_samples"])
        cfg = SamplingParams(
            guidance={self.problem.name: float(params["guidance"])},
            rescale=0.0,
            sampler="ddpm",
            ddim_steps=50,
            use_ema=True,
            batch_size=max(len(p) * n, 1),
            seed=int(params["seed"]),
            precision="fp32",
        )
        x, _ = model_samples(
            self.problem,
            self.model,
            self.schedule,
            self.norm,
            p,
            n_samples=n,
            prediction=self.config["model"]["prediction"],
            cfg=cfg,
            generator=torch.Generator().manual_seed(int(params["seed"])),
            progress=False,
        )
        out = pd.DataFrame(x, columns=[f"x{i}" for i in range(x.shape[1])])
        out.insert(0, "sample_idx", np.tile(np.arange(n), len(p)))
        out.insert(0, "row", np.repeat(np.arange(len(p)), n))
        return out


mlflow.models.set_model(CandidateSampler())
