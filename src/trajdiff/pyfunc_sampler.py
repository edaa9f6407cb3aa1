"""The registered models' pyfunc wrapper as MLflow "models from code": MLflow logs this file, not a pickle.

tracking.register_model passes this file's path as python_model; loading the model runs it, and it sets the
model to trajdiff's CandidateSampler (tracking._sampler_model_class), which reads the logged .pt weights.
"""

import mlflow

from trajdiff.tracking import _sampler_model_class

mlflow.models.set_model(_sampler_model_class()())
