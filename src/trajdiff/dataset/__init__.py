"""The data step: a problem in; its instances per split, the solver's local optima and the ground-truth V curves out."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "load_split": "generate",  # instances per split, solved from many random starts
        "normalisation_from": "generate",
        "violation_curve": "gt_violation",  # V of training solutions forward-noised to every diffusion step
        "check_split_use": "splits",  # train fits, val decides, test confirms
        "evaluation_problems": "splits",
    },
)
