"""mhch: Machine-Human Chatting Handoff (CEM, DAMI, RSSN) in PyTorch."""

__version__ = "0.1.0"
