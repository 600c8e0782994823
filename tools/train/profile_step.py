"""Time one backbone training step (forward encoder/decoder, BCE, backward, Adam) on random crops.

    python -m tools.train.profile_step        # batch 8 crops x 1500 points x 2048 queries, fp32 then bf16
"""
import time

import torch

from tools.export import nets_torch as N
torch.manual_seed(0); torch.set_num_threads(2)
enc, dec = N.random_backbone(0)
B, P, Q = 8, 1500, 2048
lo = torch.zeros(B,3); hi = lo + 1.2
pts = torch.rand(B*P,3)*1.2; ci = torch.arange(B).repeat_interleave(P)
q = torch.rand(B,Q,3)*1.0+0.1; y = (torch.rand(B,Q)>0.9).float()
opt = torch.optim.Adam(list(enc.parameters())+list(dec.parameters()), 1e-4)
for amp in [False, True]:
  for it in range(4):
    t0=time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        z = enc(pts, ci, lo, hi); t1=time.perf_counter()
        lg = dec(z, lo, hi, q)
    loss = torch.nn.functional.binary_cross_entropy_with_logits(lg.float(), y); t2=time.perf_counter()
    opt.zero_grad(); loss.backward(); opt.step(); t3=time.perf_counter()
    print(amp, f"enc {t1-t0:.2f} dec {t2-t1:.2f} bwd {t3-t2:.2f} total {t3-t0:.2f}")
