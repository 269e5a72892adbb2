"""Scene sources: procedural (``synthetic``), hand-built (``handmade``) and real logs."""
