"""Datasets into PyTorch: shard and online streams, per-sample transforms, the object classes, pose statistics.

    streams      ShardStream / OnlineStream over bop-webdataset shards (StreamOptions), make_loader
    decoded      ArraySample: a decoded sample in NumPy, and the one reader of decode_sample's result
    batch        TensorSample and Batch: a sample's tensors and a collated batch (collate_samples)
    transforms   the network-input resize and online augmentation
    objects      a BOP models folder -> model points, diameters, symmetries (ObjectSet)
    pose_stats   training-set pose statistics of a run (mean pose per class, reference depth)

Imports nothing else of train (the layer test would let it import train.geometry).
"""
