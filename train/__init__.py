"""The PyTorch trainer (PPN, MARN) that streams synthgen shards. Importing it needs no bpy."""
