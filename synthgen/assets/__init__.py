"""Object classes: metadata registry, procedural die and animal toys, mesh importer."""
