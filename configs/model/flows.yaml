# FlowS default model (paper sizes, D = 256). Keys equal the constructor arguments:
#   model.encoder -> flows.model.encoder.SceneEncoder
#   model.prior   -> flows.model.prior.LearnedPrior (+ `enabled`, `samples` read by FlowsModel)
#   model.field   -> flows.model.displacement_field.DisplacementField
#                    (+ `enabled`, `consistency`, `pairing`, `tau_pair` read by FlowsModel)
#   model.scoring -> flows.model.scoring.ScoringHead
#   model.nms     -> flows.model.nms.nms
#   loss          -> flows.losses.objective.FlowsObjective
#   optim, inference -> flows.module.FlowsModule
# context_dim of prior/field/scoring is taken from encoder.d_model; num_modes/future_steps of
# the field and scoring from the prior section.
model:
  cpu_gemm: onednn        # onednn | blas: how float32 CPU linears multiply (same fp32 arithmetic; oneDNN ran 2.2x MKL on AMD, docs/decisions.md)
  cpu_kernels: native     # native | torch: on CPU, the local attention's core, the polyline encoders' inference point layers, the prior's refiner at inference and the neighbour search by C kernels built on first use (torch ops where no C compiler works), or by torch ops; the same functions
  encoder:
    d_model: 256
    num_layers: 6
    num_heads: 8
    ffn_dim: 1024
    dropout: 0.1
    num_neighbors: 16
    memory_size: 32
    pool_size: 64          # tokens nearest a point pool_ahead m ahead of each target, searched by the field's path memory
    pool_ahead: 20.0
    compute_tokens: read  # read | all: each attention layer computes only the tokens the per-target context depends on (the same context; 28-80 % of a real scene's tokens, layer by layer), or every token
  prior:
    enabled: true          # false: base N(0, I) in normalised space (Gaussian CFM baseline)
    samples: 1             # S anchor samples per mode; Q = num_modes * samples candidates
    hidden_dim: 128
    num_layers: 2
    dropout: 0.15
    num_modes: 6
    future_steps: 80
    num_waypoints: 16
    decoder_channels: 64
    init_log_sigma: -0.5   # log sigma at the first step at initialisation
    log_sigma_rise: 0.5    # ... rising linearly by this much to the last step
    sigma_min: 0.0
    waypoint_basis: bspline  # linear | bspline: the waypoints as control points of a cubic B-spline (smooth means; docs/decisions.md)
    refiner_padding: replicate  # zeros | replicate: how the temporal decoder's convolutions pad the curve's ends
  field:
    enabled: true          # false: "prior only" (anchors are the predictions)
    consistency: true      # false: no L_cons
    pairing: posterior     # wta | posterior | uniform (docs/decisions.md; chosen by bench/paper.py, docs/decisions.md)
    tau_pair: 1.0          # metres; posterior pairing draws an anchor with prob softmax(-ADE / tau_pair)
    hidden_dim: 256
    time_embed_dim: 64
    num_heads: 8
    num_layers: 2
    dropout: 0.0
    path_neighbors: 4      # > 0: each candidate also attends to the k pool tokens nearest each of its path_waypoints
    path_waypoints: [9, 29, 49, 79]   # future step indices (1, 3, 5, 8 s)
    output_control_points: 16         # cubic B-spline control points of the displacement (0: raw T x 2 output)
    start_conditioning: true          # the path's start (anchor) as an input of the field
    parametrization: displacement     # displacement: the head emits s; endpoint: it emits the path's end Y_hat, s = (Y_hat - X_t) / (1 - t)
    endpoint_reference: start         # endpoint only: Y_hat = R + head, R = the start projected onto the head's basis (start) or 0 (zero)
  scoring:
    hidden_dim: 128
    num_heads: 4
    num_layers: 1
    dropout: 0.0
  normalizer:
    smooth_control_points: 12  # > 0: the per-step normalisation statistics projected onto that many cubic B-splines over time
  nms:
    num_out: 6
    thr_min: 2.5
    thr_max: 3.5
    length_min: 10.0       # path length (m) of the top trajectory at which the threshold starts rising
    length_max: 50.0       # ... and reaches thr_max
loss:
  lambda_nll: 1.0
  lambda_mix: 1.0
  lambda_ent: 0.01
  lambda_div: 0.1
  lambda_smooth: 0.3        # weight of L_smooth, the prior means' mean |second difference|^smooth_power in metres
  smooth_power: 2           # 2: squared (flattens kinks, spares gentle turns); 1: the roughness measure itself
  lambda_flow: 1.0
  lambda_cons: 1.0
  lambda_jump: 0.0         # weight of the jumps' direct regression on the conditional displacement Y - A (L_jump)
  lambda_rank: 0.1
  lambda_conf: 1.0
  tau_mix: 1.0
  div_margin: 3.0          # metres (paper: m in [3, 6])
  anchor_tau: 0.0          # training only: the field's paired starts are A + anchor_tau sigma eps (eq. 7), off the prior mean
  anchor_noise_control_points: 8  # eps as a cubic B-spline in time with this many control points (0: white, eq. 7 as written)
  consistency_fraction: 0.25
  consistency_levels: 5    # teacher half-steps d in {1/2, ..., 1/32}: the student learns jumps 1, 1/2, ..., 1/16 (inference.steps 1-16)
  consistency_base: velocity  # velocity: teacher at the smallest d uses the d = 0 token (grounded); field: eq. 17 literally
  rank_top_m: null         # Plackett-Luce over the whole order; an int truncates to the first m
  teacher_context: ema     # ema: EMA encoder + field as teacher; student: EMA field on the student's context (cheaper)
  field_context_grad: true # false: L_flow / L_cons do not train the shared encoder (the field reads a detached context)
optim:
  name: adamw              # adamw | adam
  lr: 1.0e-4
  weight_decay: 0.01
  betas: [0.9, 0.999]
  schedule: cosine         # cosine | multistep | constant
  warmup_steps: 1000
  milestones: [22, 24, 26, 28]   # epochs (multistep)
  gamma: 0.5
  min_lr_ratio: 0.01       # cosine floor as a fraction of lr
  total_steps: null        # null: the Trainer's estimated_stepping_batches
  ema_decay: 0.999
  ema_warmup: true
inference:
  steps: 1
  tau: 0.0                 # anchor temperature, also used to draw the training anchors
  use_ema: true
  compile: false           # torch.compile (inductor, dynamic shapes) the evaluation model on first use
  compile_encoder: auto    # auto | true | false: with compile, the encoder too (auto: not on CPU, where its eager C kernels are faster)
