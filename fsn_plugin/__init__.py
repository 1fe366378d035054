"""fsn-plugin: retrofit the FlexiSteps Network (adaptive output horizons) onto existing trajectory predictors.

    import fsn_plugin
    fsn = fsn_plugin.retrofit(model, adapter="hivt", horizons=range(5, 31))
    out = fsn(batch)   # out.horizon [N], out.prediction.traj [N, K, F, 2]
"""
from importlib.metadata import version

from fsn_plugin.labels import batch_labels
from fsn_plugin.retrofit import FlexiSteps, FSNModel, FSNOutput, retrofit
from fsn_plugin.train import FSNTrainingMixin

__version__ = version("fsn-plugin")
__all__ = ["FSNModel", "FSNOutput", "FSNTrainingMixin", "FlexiSteps", "batch_labels", "retrofit", "__version__"]
