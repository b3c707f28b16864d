"""Sensor geometry: range-image projection (`projection`) and sensor models and presets (`sensors`)."""
