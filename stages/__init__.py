"""One thin module per DVC stage: read params.yaml and input files, call pipeline/, write outputs."""
