"""MHCH models: plain ``nn.Module`` classes that map a :class:`~mhch.data.batching.Batch`
to a :class:`~mhch.models.base.ModelOutput`. They know nothing of files, configs or the CLI."""
