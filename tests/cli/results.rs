//! Results and inputs: unusable results exit non-zero, sensors matched by id, bounded arguments, short messages.
