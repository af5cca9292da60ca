"""Demo recording: the scripted expert's demonstrations recorded on the simulator's workers (``record``), the one
config that says which and how (``config.DemoRecording``) and the LIBERO-format HDF5 file each task's go into
(``demo_file``). Above ``sim/``; the data source of recorded demos reads from here."""
