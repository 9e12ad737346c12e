"""stzfield: STZ model of sheared, vibrated fault gouge resolved across the layer."""

