"""Evaluation metrics: image quality (PSNR, SSIM, LPIPS-VGG) and pose accuracy (AUC V1/V2, Sim(3) centres)."""
