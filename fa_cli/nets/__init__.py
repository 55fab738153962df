"""The networks: the C kernels and their autograd Functions, Frame Attention, its variants, the policies, and the registry."""
