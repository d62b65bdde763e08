"""sailnav export: the PyTorch reference model (Unal, Can, Yemez 2019), training, ONNX export, fixtures."""
