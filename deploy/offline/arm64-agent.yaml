# The Raspberry Pi path, emulated: agent-3 of the compose swarm on the arm64 runtime image (qemu-user
# registered with binfmt_misc, deploy/offline/engine.sh), beside amd64 agents. `make e2e` uses it:
#   docker compose -f compose.yaml -f deploy/offline/compose.yaml -f deploy/offline/arm64-agent.yaml up -d agent-3
# Mixed architectures share nothing architecture-specific: every image carries its own precompiled
# kernels, and no volume is shared between agents.
services:
  agent-3:
    image: ${DMPC_ARM64_IMAGE:-dmpc-agent:0.1.0-arm64}
    platform: linux/arm64
    healthcheck:
      start_period: 600s  # Python under emulation starts in tens of seconds
      timeout: 20s
