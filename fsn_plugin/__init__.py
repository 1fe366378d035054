"""fsn-plugin: retrofit the FlexiSteps Network (adaptive output horizons) onto existing trajectory predictors.

    import fsn_plugin
    fsn = fsn_plugin.retrofit(model, adapter="hivt", horizons=range(5, 31))   # or config=fsn_plugin.FSNConfig(...)
    out = fsn(batch)   # out.horizon [N], out.prediction.traj [N, K, F, 2]
    fsn.save_pretrained("fsn-hivt"); fsn_plugin.from_pretrained(model, "fsn-hivt")
"""
from importlib.metadata import version

from fsn_plugin.labels import batch_labels
from fsn_plugin.fsn_config import FSNConfig
from fsn_plugin.retrofit import FlexiSteps, FSNModel, FSNOutput, from_pretrained, retrofit
from fsn_plugin.train import FSNTrainingMixin

__version__ = version("fsn-plugin")
__all__ = ["FSNConfig", "FSNModel", "FSNOutput", "FSNTrainingMixin", "FlexiSteps", "batch_labels", "from_pretrained",
           "retrofit", "__version__"]
