"""The Multi-Attentional Refinement Network (method sections 3.2-3.4): the network, its refinement step, its method.

    network          MARN: ResNet-18 embedding, FlowNetS flow, attention, pose residual head
    crop_window      crop windows around a pose estimate and their intrinsics
    crop_render      the object alone at a pose, rendered into a crop with Mitsuba 3
    pose_update      applying MARN's residual to a pose, and the residual between two poses
    refiner          one refinement iteration: crops, the render, the update, L_ref
    refine_samples   training samples: ground-truth poses perturbed as in the method
    method           MARN behind the train.method.Method interface (`python -m train marn`)

Imports train.geometry, train.backbones, train.data, train.method and train.ppn (its model-point losses).
"""
