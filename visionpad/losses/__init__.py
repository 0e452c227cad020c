"""Pure loss functions: image L1, Monodepth2-style photometric consistency."""
