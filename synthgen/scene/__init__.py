"""Scene: the validated config, the sampler that draws a SceneSpec from it, poses, backgrounds."""
