"""Built-in pretraining methods, one module each; importing this package registers them.

============  ==========================================================  ========  =============================
name          what initializes the encoder                                trains    module
============  ==========================================================  ========  =============================
``grmc``      the paper's method: RGB query, gradient-field key           yes       :mod:`.grmc`
``moco``      MoCo v2: query and key are two lightly ``MoCoV2Transform``  yes       :mod:`.moco`
              views of the RGB image; GRMC's head, queue, loss, optimizer
``rotation``  RotNet (Gidaris et al. 2018): 4-way 0/90/180/270 degrees    yes       :mod:`.rotation`
``exemplar``  Exemplar-CNN (Dosovitskiy et al. 2014): a seed image is     yes       :mod:`.exemplar`
              its own class; classify heavy augmentations to their seed
``densecl``   DenseCL (Wang et al. 2021): MoCo v2 plus a dense contrast   yes       :mod:`.densecl`
              between matched feature-map locations, a second queue
``vicregl``   VICRegL (Bardes et al. 2022): VICReg of pooled features     yes       :mod:`.vicregl`
              and of map locations matched by feature and by position
``detcon``    DetCon-S (Hénaff et al. 2021): contrast pooled features of  yes       :mod:`.detcon`
              unsupervised (k-means) image regions across two views
``random``    He et al. 2015: Kaiming-normal (fan_out, ReLU) init         no        :mod:`.initializers`
``imagenet``  timm's supervised ImageNet weights from a local file        no        :mod:`.initializers`
============  ==========================================================  ========  =============================

Every method pretrains (or initializes) the same timm backbone and is
exported by the same :meth:`PretrainMethod.export`, so the depth network that
loads it cannot tell the methods apart; only the pretext differs. Shared
bases: :mod:`.base` (every method), :mod:`.moco_base` (``grmc``, ``moco``,
``densecl``), :mod:`.classifier` (``rotation``, ``exemplar``); the dense
methods read feature maps through :mod:`.dense` and share view plumbing in
:mod:`.views`.

    >>> from grmc_plugin.registry import get_method
    >>> [name for name in ("grmc", "moco", "rotation", "exemplar", "densecl", "vicregl", "detcon", "random",
    ...                    "imagenet") if not get_method(name).requires_training]
    ['random', 'imagenet']
"""

# Every built-in method module is imported here: its @register_method runs on
# import, and the method registry imports this package to find the built-ins.
from grmc_plugin.methods.base import PretrainMethod, method_arguments
from grmc_plugin.methods.densecl import DenseCL
from grmc_plugin.methods.detcon import DetConS
from grmc_plugin.methods.exemplar import ExemplarCNN
from grmc_plugin.methods.grmc import GradMoCo
from grmc_plugin.methods.initializers import ImageNetInit, RandomInit
from grmc_plugin.methods.moco import MoCoV2
from grmc_plugin.methods.moco_base import MoCoBase
from grmc_plugin.methods.rotation import RotNet
from grmc_plugin.methods.vicregl import VICRegL

__all__ = [
    "PretrainMethod",
    "MoCoBase",
    "GradMoCo",
    "MoCoV2",
    "RotNet",
    "ExemplarCNN",
    "DenseCL",
    "VICRegL",
    "DetConS",
    "RandomInit",
    "ImageNetInit",
    "method_arguments",
]
