"""Networks: the PointNet shape encoder and the x0-predicting interaction denoiser."""
