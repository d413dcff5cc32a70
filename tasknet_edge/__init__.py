"""tasknet-edge: send only what a remote, frozen task network needs.

Data flows one way: data -> task model -> split -> codec -> training -> export -> check -> bench.
Heavy libraries (torch, TensorFlow) are imported inside the functions that need them, so that
``tasknet --help`` stays instant.
"""

__version__ = "0.1.0"
