"""The networks the methods build on, written out by hand (no torchvision), and reading local weights.

    darknet   Darknet-19 (YOLOv2's encoder) with the passthrough layer; Darknet .weights I/O
    resnet    ResNet-18 (MARN's feature embedding)
    flownet   FlowNetSimple (MARN's flow estimation)
    weights   torch.load(weights_only=True) and strict state-dict loading with clear messages

Imports nothing else of train.
"""
