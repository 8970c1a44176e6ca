"""Renderer backends behind one interface (base.Renderer); each loads its engine lazily."""
