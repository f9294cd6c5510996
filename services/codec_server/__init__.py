"""The codec server: serves codec bundles on Zenoh (`dmpc codec-server`)."""
