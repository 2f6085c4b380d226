"""Inference: the frozen pre-trained model's export, and the prediction and evaluation loops of the heads."""
