# Install layout and the Debian package.
#
#   cmake --install build --prefix DIR     # a prefix that runs from DIR alone
#   (cd build && cpack)                    # build/qualm_<version>_amd64.deb, for /usr
#
# Layout (install/paths.hpp finds the data directory from <exe>/../share/qualm):
#   bin/                      qualm, the services, qualm-camera-bridge
#   share/qualm/qos/          qualm.xml
#   share/qualm/web/          the dashboard's pages and the npm chart library they load
#   share/qualm/scenes/       scene, task and shift files
#   share/qualm/models/       shipped weights, calibration files, model cards
#   share/qualm/deploy/       the example config (qualm.env, robot-config.json)
#   lib/systemd/system/       the units of deploy/
#   etc/qualm/                qualm.env, robot-config.json (the package: /etc/qualm)
include(GNUInstallDirs)
set(QUALM_INSTALL_DATADIR ${CMAKE_INSTALL_DATADIR}/qualm)

install(TARGETS qualm qualm-policy qualm-uncertainty qualm-robot qualm-storage qualm-dashboard
                qualm-camera-bridge
        RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})

install(FILES services/qos/qualm.xml DESTINATION ${QUALM_INSTALL_DATADIR}/qos)
# Makes a DDS Security directory (qualm demo --secure runs it; docs/deploy.md).
install(PROGRAMS scripts/make-certs DESTINATION ${QUALM_INSTALL_DATADIR}/scripts)
install(DIRECTORY scenes/ DESTINATION ${QUALM_INSTALL_DATADIR}/scenes
        FILES_MATCHING PATTERN "*.json")
install(DIRECTORY models/ DESTINATION ${QUALM_INSTALL_DATADIR}/models
        FILES_MATCHING PATTERN "*.qvla" PATTERN "*.calibration.json" PATTERN "*.md")
install(DIRECTORY web/ DESTINATION ${QUALM_INSTALL_DATADIR}/web
        PATTERN node_modules EXCLUDE PATTERN package.json EXCLUDE
        PATTERN package-lock.json EXCLUDE)

# The pages import uPlot from /node_modules/uplot/dist (web/package-lock.json pins it;
# `npm ci` in web/ fetches it). Checked when installing, not when configuring: build/ is
# configured once, and scripts/test-browser may run npm ci after that. A staged install
# without it still runs (the services do not need it); the package refuses to be made
# without it (QUALM_REQUIRE_WEB_VENDOR, set by CPack below).
set(QUALM_UPLOT_DIR ${PROJECT_SOURCE_DIR}/web/node_modules/uplot)
install(CODE "
  set(uplot \"${QUALM_UPLOT_DIR}\")
  set(files \"\${uplot}/dist/uPlot.esm.js\" \"\${uplot}/dist/uPlot.min.css\")
  # file(INSTALL) adds $DESTDIR itself (cpack installs with one).
  set(dest \"\${CMAKE_INSTALL_PREFIX}/${QUALM_INSTALL_DATADIR}/web/node_modules/uplot\")
  if(EXISTS \"\${uplot}/dist/uPlot.esm.js\" AND EXISTS \"\${uplot}/dist/uPlot.min.css\")
    file(INSTALL \${files} DESTINATION \"\${dest}/dist\")
    file(INSTALL \"\${uplot}/LICENSE\" \"\${uplot}/package.json\" DESTINATION \"\${dest}\")
  elseif(QUALM_REQUIRE_WEB_VENDOR)
    message(FATAL_ERROR \"\${uplot} is missing: run (cd web && npm ci) before packaging\")
  else()
    message(WARNING \"\${uplot} is missing: the installed dashboard's charts will not load; \"
                    \"run (cd web && npm ci) and install again\")
  endif()")

install(FILES deploy/qualm-policy@.service deploy/qualm-uncertainty@.service
              deploy/qualm-storage.service deploy/qualm-dashboard.service
              deploy/qualm-discovery.service
        DESTINATION lib/systemd/system)
install(FILES deploy/qualm.env deploy/robot-config.json
        DESTINATION ${QUALM_INSTALL_DATADIR}/deploy)
# The units read /etc/qualm. A staged prefix gets <prefix>/etc/qualm; the package, whose
# prefix is /usr, gets /etc/qualm (QUALM_INSTALL_SYSCONF, set by CPack below). Evaluated
# when installing, so one build tree makes both.
install(CODE "if(NOT DEFINED QUALM_INSTALL_SYSCONF)
  set(QUALM_INSTALL_SYSCONF etc/qualm)
endif()")
install(FILES deploy/qualm.env deploy/robot-config.json DESTINATION "\${QUALM_INSTALL_SYSCONF}")

# The Debian package: qualm_<version>_amd64.deb, installed under /usr, dependencies from
# dpkg-shlibdeps (Debian package names of the shared libraries the binaries link).
set(CPACK_GENERATOR DEB)
set(CPACK_PACKAGE_NAME qualm)
set(CPACK_PACKAGE_VERSION ${PROJECT_VERSION})
set(CPACK_PACKAGE_CONTACT "Qualm maintainers <maintainers@qualm.invalid>")
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY
    "Run-time failure detection for Vision-Language-Action robot policies")
set(CPACK_PACKAGE_DESCRIPTION
    "Qualm's DDS services (policy, uncertainty, storage, dashboard, a simulated robot), the \
qualm command, a camera bridge example, the shipped models, scenes, QoS profiles and \
systemd units.")
set(CPACK_PACKAGING_INSTALL_PREFIX /usr)
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_SECTION science)
set(CPACK_DEBIAN_PACKAGE_SHLIBDEPS ON)
# The discovery unit runs Fast DDS's discovery server, which no binary links.
set(CPACK_DEBIAN_PACKAGE_SUGGESTS fastdds-tools)
# scripts/make-certs (DDS Security) needs openssl.
set(CPACK_DEBIAN_PACKAGE_RECOMMENDS openssl)
# From /usr, ../etc/qualm is /etc/qualm.
set(CPACK_CUSTOM_INSTALL_VARIABLES "QUALM_INSTALL_SYSCONF=../etc/qualm"
                                   "QUALM_REQUIRE_WEB_VENDOR=ON")
# dpkg keeps an administrator's edits of these on upgrade and removal.
file(WRITE ${PROJECT_BINARY_DIR}/debian/conffiles
     "/etc/qualm/qualm.env\n/etc/qualm/robot-config.json\n")
# The units run as the qualm system user (docs/deploy.md, "Running without root"). postinst
# makes it and /var/lib/qualm, the one directory the units write (storage's database), on
# every configure: it changes nothing when both exist. QUALM_SECURITY's directory holds
# private keys that only this user may read; postinst does not touch an administrator's
# keys, it warns when they are readable by others or not by the qualm group.
file(WRITE ${PROJECT_BINARY_DIR}/debian/postinst [=[#!/bin/sh
set -e
if [ "$1" = configure ]; then
  if ! getent passwd qualm > /dev/null; then
    adduser --system --group --home /var/lib/qualm --no-create-home \
      --gecos "Qualm services" qualm
  fi
  install -d -o qualm -g qualm -m 0750 /var/lib/qualm
  security=/etc/qualm/security
  if [ -d "$security" ]; then
    if [ "$(stat -c %G "$security")" != qualm ] ||
       [ -n "$(find "$security" -perm /o=rwx -print -quit)" ]; then
      echo "qualm: $security must be owned root:qualm, directories 0750, files 0640:" >&2
      echo "  chown -R root:qualm $security; chmod -R u=rwX,g=rX,o= $security" >&2
    fi
  fi
fi
exit 0
]=])
# purge keeps the qualm user and group (files elsewhere, the keys among them, may still be
# theirs; Debian leaves system users in place) and the database: /var/lib/qualm goes only
# when it is empty.
file(WRITE ${PROJECT_BINARY_DIR}/debian/postrm [=[#!/bin/sh
set -e
if [ "$1" = purge ] && [ -d /var/lib/qualm ]; then
  rmdir --ignore-fail-on-non-empty /var/lib/qualm
fi
exit 0
]=])
file(CHMOD ${PROJECT_BINARY_DIR}/debian/postinst ${PROJECT_BINARY_DIR}/debian/postrm
     PERMISSIONS OWNER_READ OWNER_WRITE OWNER_EXECUTE GROUP_READ GROUP_EXECUTE
                 WORLD_READ WORLD_EXECUTE)
set(CPACK_DEBIAN_PACKAGE_CONTROL_EXTRA ${PROJECT_BINARY_DIR}/debian/conffiles
                                       ${PROJECT_BINARY_DIR}/debian/postinst
                                       ${PROJECT_BINARY_DIR}/debian/postrm)
# postinst runs adduser.
set(CPACK_DEBIAN_PACKAGE_DEPENDS adduser)
set(CPACK_DEBIAN_PACKAGE_CONTROL_STRICT_PERMISSION ON)
include(CPack)
