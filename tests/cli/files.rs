//! Files: what magcal writes goes through the atomic path, reading never writes, outputs never clobber inputs.
