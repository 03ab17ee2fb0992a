"""The network layer (DESIGN step 7): checkpoints, the numpy engine, the torch module and its
ONNX export. Imports core and avatar only."""
