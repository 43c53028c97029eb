"""MetaWorld (and later Adroit) tasks as MJX environments, their scripted experts and accelerator point clouds.
Loaded by the afro core (embedded in the Rust binary, or from the wheel); Python only where MJX must run."""
