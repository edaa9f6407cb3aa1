"""The models step: the data in; every (arm, seed) denoiser trained, saved and loaded, and candidates drawn from it."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "train_models": "training",  # each (trained arm, seed) model in a worker process
        "build_model": "models",  # the saved-model format shared by train, sample and solve
        "load_trained": "models",
        "load_normaliser": "models",
        "model_samples": "sampler",  # candidates: the CFG DDPM, uniform guesses, retrieval
        "uniform_samples": "sampler",
        "nearest_samples": "sampler",
    },
)
