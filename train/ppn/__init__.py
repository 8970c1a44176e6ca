"""The Pose Proposal Network (method sections 3.1, 3.3): the network, its targets, losses, decoding, and its method.

    network              PPN: Darknet-19 encoder -> S x S grid of per-class poses and confidences
    targets, losses      grid targets (3.1) and L_PPN (Eqs. 3.7-3.9)
    decode               outputs -> per-cell poses and detections (threshold + NMS)
    method               PPN behind the train.method.Method interface (`python -m train ppn`)
    two_stage_network    the CPU configuration: class-agnostic grid detector + crop network
    two_stage            that configuration as a method (`python -m train ppn --size cpu`)
    objectness, crop_spec, crop_rotation, crop_pool   its stage 1, its crops and its stage-2 head
    two_stage_diagnostics   which stage an evaluation error comes from

Imports train.geometry, train.backbones, train.data and train.method.
"""
