"""Low-level walking (the pretrained holosoma policy) and the privileged obstacle teacher."""
