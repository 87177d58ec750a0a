"""Generated gRPC stubs (``make proto``); the contract is protos/flappy_dist/v1/replay.proto."""
