"""`make demo`: run what the unit has on the bundled defaults and show the result."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2

from comms.config_store import load_site_file
from firmware_host import cli
from firmware_host.site_overlay import draw_site

import config as config_pkg

OUT = Path("demo_out")


def main() -> int:
    config_dir = Path(config_pkg.__file__).resolve().parent
    OUT.mkdir(exist_ok=True)
    print("== towerwatch demo ==\n")
    print("-- 1. the bundled unit config and site (towerwatch config check)")
    rc = cli.main(["config", "check", "--config", str(config_dir / "default.toml"),
                   "--state-dir", str(OUT / "state")])
    if rc:
        return rc
    print("\n-- 2. the site models as the camera sees them")
    for site_file in sorted((config_dir / "sites").glob("*.toml")):
        site = load_site_file(site_file)
        path = OUT / f"site_{site.site_id}.png"
        cv2.imwrite(str(path), draw_site(site))
        print(f"   {site_file.name}: {path}")
    print("\n-- 3. geometry speed on this machine (towerwatch bench)")
    rc = cli.main(["bench", "--repeat", "3"])
    print(f"\nfiles are in {OUT.resolve()}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
