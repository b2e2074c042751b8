"""Model builders: the API the training, export and bench code build every network through.

  build_classifier(*, num_classes=23, pretrained=True) -> Classifier
  build_segmenter(arch="effnet_lite0_fcn8s", *, num_classes=23, crf_iterations=5,
                  backbone_weights="imagenet" | None | path, **crf_options) -> Segmenter

Both take float32 [N,3,H,W] RGB in 0..255 (normalisation is inside the model).
"""
from matmap.export.models.builders import (DEFAULT_ARCH, DEFAULT_NUM_CLASSES, VGG16_WEIGHTS_ENV, ARCHS, Classifier,
                                           CrfRnn, EfficientNetLite0, Segmenter, VGG16Backbone, build_classifier,
                                           build_segmenter, load_imagenet_state_dict, manual_softmax, parse_arch)
from matmap.export.models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint

__all__ = ["Checkpoint", "load_checkpoint", "save_checkpoint", "ARCHS", "DEFAULT_ARCH", "Classifier", "CrfRnn", "EfficientNetLite0", "Segmenter",
           "VGG16Backbone", "build_classifier", "build_segmenter", "manual_softmax", "parse_arch"]
