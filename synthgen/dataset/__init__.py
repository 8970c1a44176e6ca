"""Dataset: bop-webdataset shards, manifests, BOP units and conversion, the render pipeline."""
