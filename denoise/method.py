"""The paper's denoiser (method ``ours``) -- being written; registers nothing yet."""
