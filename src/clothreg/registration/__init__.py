"""Registration by multi-stage manifold guidance of the diffusion prior (paper, Sec. 3.3).

``guidance`` holds the measurement terms d(V̂) (pure torch); ``sampler`` the guided DDIM
loop, which only sees terms and never where their targets come from.
"""
