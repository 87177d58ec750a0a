# The paper's settings (Table 4). Sections for the agent, actors and learner come with their code.
replay:
  tables:
    - name: experience
      max_size: 1000000
      sampler: uniform
      remover: fifo
      max_times_sampled: 0   # 0: items leave only by FIFO eviction
      # 32 samples per insert with 10% tolerance; sampling starts at 1000 items (actor warm-up).
      rate_limiter: {samples_per_insert: 32, min_size_to_sample: 1000, error_buffer: 3200}
      signature:
        stacked: obs        # each item stacks 16 LIDAR frames: the episodic memory
        stack: 16
        fields:
          obs: {dtype: float32, shape: [180]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
